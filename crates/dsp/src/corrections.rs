//! Correction functions: a grid over impact position, speed and static load holding, per
//! feature, the factor by which the raw feature is divided. Inputs off the grid are flagged and
//! never extrapolated. Stored as JSON with provenance (site hash, twin version, grid, command).

use flatd_types::{FeatureSet, FlagCode, QualityFlag, Site};
use serde::{Deserialize, Serialize};

use crate::DspError;

/// Where a correction table comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// SHA-256 of the site file and its track file ([`Site::hash`]).
    pub site_hash: String,
    /// Site id.
    pub site_id: String,
    /// [`flatd_types::TWIN_VERSION`] of the twin that produced the curves.
    pub twin_version: String,
    /// Command line that produced the table.
    pub command_line: String,
    /// Free notes: flats used, shape agreement found, seeds.
    #[serde(default)]
    pub notes: Vec<String>,
}

/// Per-feature correction factors on a regular (not necessarily uniform) grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorrectionTable {
    /// Provenance.
    pub provenance: Provenance,
    /// Impact positions, site coordinates, m, strictly increasing.
    pub positions_m: Vec<f64>,
    /// Speeds, m/s, strictly increasing.
    pub speeds_mps: Vec<f64>,
    /// Static wheel loads, N, strictly increasing.
    pub loads_n: Vec<f64>,
    /// Factors `[peak, rms, pp1, pp2]` at grid node `(ix, iv, il)`, stored at index
    /// `(ix * speeds.len() + iv) * loads.len() + il`. Raw / factor = corrected.
    pub factors: Vec<[f64; 4]>,
    /// Quasi-static gain per speed node: rail quasi-static acceleration peak / (v^2 P), 1/(N m),
    /// measured through the DSP on the twin; used to estimate the static load. Empty: use the
    /// analytic beam-on-foundation value.
    #[serde(default)]
    pub quasi_static_gain: Vec<f64>,
    /// How each feature falls off with the distance between the impact and a sensor, per speed
    /// node: what the combined features are estimated with when a sensor is left out. Absent
    /// in tables derived before it was added (the combined features are then the mean of the
    /// sensors that are left).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor_attenuation: Option<SensorAttenuation>,
}

/// A feature at one sensor against the impact's distance from it, relative to its value at
/// distance 0 (a struck point under the sensor), fitted on the twin runs of the derivation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorAttenuation {
    /// |impact position - sensor position|, m, from 0, strictly increasing.
    pub distances_m: Vec<f64>,
    /// `[peak, rms, pp1, pp2]` at speed node `iv` (the table's `speeds_mps`) and distance
    /// `id`, index `iv * distances_m.len() + id`; 1 at distance 0.
    pub values: Vec<[f64; 4]>,
}

/// Which grid axis an input fell off.
fn axis_flag(code: FlagCode, what: &str, x: f64, grid: &[f64], unit: &str) -> QualityFlag {
    QualityFlag {
        code,
        channel: None,
        detail: format!(
            "{what} {x:.3} {unit} outside the correction grid [{:.3}, {:.3}] {unit}: correction taken at the edge, not extrapolated",
            grid.first().copied().unwrap_or(f64::NAN),
            grid.last().copied().unwrap_or(f64::NAN)
        ),
    }
}

/// Index and weight for linear interpolation, with whether `x` was inside the axis.
fn locate(grid: &[f64], x: f64) -> (usize, f64, bool) {
    let n = grid.len();
    if n == 1 {
        return (0, 0.0, x == grid[0]);
    }
    let tol = 1e-9 * (grid[n - 1] - grid[0]).abs().max(1.0);
    if !(x.is_finite()) {
        return (0, 0.0, false);
    }
    if x <= grid[0] {
        return (0, 0.0, x >= grid[0] - tol);
    }
    if x >= grid[n - 1] {
        return (n - 2, 1.0, x <= grid[n - 1] + tol);
    }
    let i = grid
        .partition_point(|g| *g <= x)
        .saturating_sub(1)
        .min(n - 2);
    let w = (x - grid[i]) / (grid[i + 1] - grid[i]);
    (i, w, true)
}

impl CorrectionTable {
    /// Checks the structure: axes strictly increasing and finite, factor count, factors finite
    /// and positive.
    pub fn validate(&self) -> Result<(), DspError> {
        for (name, g) in [
            ("positions_m", &self.positions_m),
            ("speeds_mps", &self.speeds_mps),
            ("loads_n", &self.loads_n),
        ] {
            if g.is_empty()
                || g.iter().any(|x| !x.is_finite())
                || g.windows(2).any(|w| w[1] <= w[0])
            {
                return Err(DspError::Corrections(format!(
                    "axis `{name}` must be non-empty, finite and strictly increasing, got {g:?}"
                )));
            }
        }
        let n = self.positions_m.len() * self.speeds_mps.len() * self.loads_n.len();
        if self.factors.len() != n {
            return Err(DspError::Corrections(format!(
                "`factors` holds {} nodes, the grid has {n}",
                self.factors.len()
            )));
        }
        if let Some(i) = self
            .factors
            .iter()
            .position(|f| f.iter().any(|x| !(x.is_finite() && *x > 0.0)))
        {
            return Err(DspError::Corrections(format!(
                "factor at node {i} is not finite and positive: {:?}",
                self.factors[i]
            )));
        }
        if let Some(a) = &self.sensor_attenuation {
            let d = &a.distances_m;
            if d.len() < 2
                || d[0] != 0.0
                || d.iter().any(|x| !x.is_finite())
                || d.windows(2).any(|w| w[1] <= w[0])
            {
                return Err(DspError::Corrections(format!(
                    "`sensor_attenuation.distances_m` must start at 0 and be finite and strictly increasing, got {d:?}"
                )));
            }
            if a.values.len() != d.len() * self.speeds_mps.len() {
                return Err(DspError::Corrections(format!(
                    "`sensor_attenuation.values` holds {} nodes, {} distances x {} speeds need {}",
                    a.values.len(),
                    d.len(),
                    self.speeds_mps.len(),
                    d.len() * self.speeds_mps.len()
                )));
            }
            if let Some(i) = a
                .values
                .iter()
                .position(|f| f.iter().any(|x| !(x.is_finite() && *x > 0.0)))
            {
                return Err(DspError::Corrections(format!(
                    "sensor attenuation at node {i} is not finite and positive: {:?}",
                    a.values[i]
                )));
            }
        }
        if !self.quasi_static_gain.is_empty()
            && self.quasi_static_gain.len() != self.speeds_mps.len()
        {
            return Err(DspError::Corrections(format!(
                "`quasi_static_gain` has {} values for {} speeds",
                self.quasi_static_gain.len(),
                self.speeds_mps.len()
            )));
        }
        Ok(())
    }

    /// Checks that the table was derived for this site (same file hash) and this twin.
    pub fn check_site(&self, site: &Site) -> Result<(), DspError> {
        if self.provenance.site_hash != site.hash {
            return Err(DspError::Corrections(format!(
                "table derived for site hash {} (site `{}`), this site `{}` has hash {}: re-derive with `flatd corrections`",
                self.provenance.site_hash, self.provenance.site_id, site.id, site.hash
            )));
        }
        if self.provenance.twin_version != flatd_types::TWIN_VERSION {
            return Err(DspError::Corrections(format!(
                "table derived with twin {}, this build has {}: re-derive with `flatd corrections`",
                self.provenance.twin_version,
                flatd_types::TWIN_VERSION
            )));
        }
        Ok(())
    }

    /// Parses a table from JSON and validates it.
    pub fn from_json(text: &str) -> Result<Self, DspError> {
        let t: Self =
            serde_json::from_str(text).map_err(|e| DspError::Corrections(format!("JSON: {e}")))?;
        t.validate()?;
        Ok(t)
    }

    /// Pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    fn node(&self, ix: usize, iv: usize, il: usize) -> [f64; 4] {
        let (nv, nl) = (self.speeds_mps.len(), self.loads_n.len());
        self.factors[(ix * nv + iv) * nl + il]
    }

    /// Interpolated factors at (position, speed, load) and flags for each axis the point lies
    /// off (the factor is then taken at the grid edge).
    pub fn factor(
        &self,
        position_m: f64,
        speed_mps: f64,
        load_n: f64,
    ) -> ([f64; 4], Vec<QualityFlag>) {
        let mut flags = Vec::new();
        let (ix, wx, inx) = locate(&self.positions_m, position_m);
        let (iv, wv, inv) = locate(&self.speeds_mps, speed_mps);
        let (il, wl, inl) = locate(&self.loads_n, load_n);
        if !inx {
            flags.push(axis_flag(
                FlagCode::ImpactOutOfRange,
                "impact position",
                position_m,
                &self.positions_m,
                "m",
            ));
        }
        if !inv {
            flags.push(axis_flag(
                FlagCode::SpeedOutOfRange,
                "speed",
                speed_mps,
                &self.speeds_mps,
                "m/s",
            ));
        }
        if !inl {
            flags.push(axis_flag(
                FlagCode::LoadOutOfRange,
                "static load",
                load_n,
                &self.loads_n,
                "N",
            ));
        }
        let dims = [
            self.positions_m.len() > 1,
            self.speeds_mps.len() > 1,
            self.loads_n.len() > 1,
        ];
        let mut out = [0.0; 4];
        for cx in 0..=usize::from(dims[0]) {
            for cv in 0..=usize::from(dims[1]) {
                for cl in 0..=usize::from(dims[2]) {
                    let w = (if cx == 1 {
                        wx
                    } else {
                        1.0 - wx * f64::from(u8::from(dims[0]))
                    }) * (if cv == 1 {
                        wv
                    } else {
                        1.0 - wv * f64::from(u8::from(dims[1]))
                    }) * (if cl == 1 {
                        wl
                    } else {
                        1.0 - wl * f64::from(u8::from(dims[2]))
                    });
                    if w == 0.0 {
                        continue;
                    }
                    let f = self.node(ix + cx, iv + cv, il + cl);
                    for k in 0..4 {
                        out[k] += w * f[k];
                    }
                }
            }
        }
        (out, flags)
    }

    /// Corrected features (raw / factor) and the flags of any axis the input lay off. When a
    /// flag is returned the correction was taken at the grid edge: callers withhold the result.
    pub fn apply(
        &self,
        raw: &FeatureSet,
        position_m: f64,
        speed_mps: f64,
        load_n: f64,
    ) -> (FeatureSet, Vec<QualityFlag>) {
        let (f, flags) = self.factor(position_m, speed_mps, load_n);
        let r = raw.to_array();
        (
            FeatureSet::from_array([r[0] / f[0], r[1] / f[1], r[2] / f[2], r[3] / f[3]]),
            flags,
        )
    }

    /// The sensor attenuation `[peak, rms, pp1, pp2]` at `distance_m` from a sensor and
    /// `speed_mps`, interpolated linearly in its logarithm and held at the edges; `None` when
    /// the table has none.
    pub fn sensor_attenuation_at(&self, distance_m: f64, speed_mps: f64) -> Option<[f64; 4]> {
        let a = self.sensor_attenuation.as_ref()?;
        let nd = a.distances_m.len();
        let (id, wd, _) = locate(&a.distances_m, distance_m.abs());
        let (iv, wv) = if self.speeds_mps.len() == 1 {
            (0, 0.0)
        } else {
            let (i, w, _) = locate(&self.speeds_mps, speed_mps);
            (i, w)
        };
        let nv = self.speeds_mps.len();
        let mut out = [0.0; 4];
        for (cv, w1) in [(0, 1.0 - wv), (1, wv)] {
            for (cd, w2) in [(0, 1.0 - wd), (1, wd)] {
                let w = w1 * w2;
                if w == 0.0 {
                    continue;
                }
                let v = a.values[(iv + cv).min(nv - 1) * nd + (id + cd).min(nd - 1)];
                for k in 0..4 {
                    out[k] += w * v[k].ln();
                }
            }
        }
        Some(out.map(f64::exp))
    }

    /// Quasi-static gain (acceleration peak / (v^2 P)) at `speed_mps`, if the table holds one.
    pub fn quasi_static_gain_at(&self, speed_mps: f64) -> Option<f64> {
        if self.quasi_static_gain.is_empty() {
            return None;
        }
        let (i, w, _) = locate(&self.speeds_mps, speed_mps);
        if self.speeds_mps.len() == 1 {
            return Some(self.quasi_static_gain[0]);
        }
        Some(self.quasi_static_gain[i] * (1.0 - w) + self.quasi_static_gain[i + 1] * w)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn table() -> CorrectionTable {
        let positions_m = vec![1.0, 2.0, 3.0];
        let speeds_mps = vec![10.0, 20.0];
        let loads_n = vec![50e3, 80e3];
        let mut factors = Vec::new();
        for x in &positions_m {
            for v in &speeds_mps {
                for l in &loads_n {
                    // Separable, multilinear: trilinear interpolation reproduces it exactly.
                    let f = (1.0 + x) * (v / 10.0) * (l / 50e3);
                    factors.push([f, 2.0 * f, 3.0 * f, 4.0 * f]);
                }
            }
        }
        CorrectionTable {
            provenance: Provenance {
                site_hash: "h".into(),
                site_id: "s".into(),
                twin_version: flatd_types::TWIN_VERSION.into(),
                command_line: "test".into(),
                notes: vec![],
            },
            positions_m,
            speeds_mps,
            loads_n,
            factors,
            quasi_static_gain: vec![],
            sensor_attenuation: None,
        }
    }

    #[test]
    fn trilinear_exact_on_multilinear_data() {
        let t = table();
        t.validate().unwrap();
        let (f, flags) = t.factor(1.7, 13.0, 61e3);
        assert!(flags.is_empty());
        let want = 2.7 * 1.3 * (61e3 / 50e3);
        // Multilinear function: interpolation is exact up to rounding.
        assert!(
            (f[0] - want).abs() < 1e-12 * want.max(1.0),
            "{} vs {want}",
            f[0]
        );
        assert!((f[3] - 4.0 * want).abs() < 1e-11);
        let raw = FeatureSet::from_array([want, 2.0 * want, 3.0 * want, 4.0 * want]);
        let (c, _) = t.apply(&raw, 1.7, 13.0, 61e3);
        for x in c.to_array() {
            assert!((x - 1.0).abs() < 1e-12);
        }
    }

    /// A table whose attenuation is exp(-a_k d) with a rate that doubles from 10 to 20 m/s:
    /// log-linear in distance and linear in the rate, so interpolation reproduces it exactly.
    pub(crate) fn table_with_attenuation() -> CorrectionTable {
        let mut t = table();
        let distances_m: Vec<f64> = (0..=20).map(|j| j as f64 * 0.1).collect();
        let mut values = Vec::new();
        for v in &t.speeds_mps {
            for d in &distances_m {
                values.push([1.0, 1.5, 2.0, 2.5].map(|a: f64| (-a * v / 10.0 * d).exp()));
            }
        }
        t.sensor_attenuation = Some(SensorAttenuation {
            distances_m,
            values,
        });
        t
    }

    #[test]
    fn sensor_attenuation_interpolates_in_log_and_holds_at_the_edges() {
        let t = table_with_attenuation();
        t.validate().unwrap();
        // 15 m/s: rate 1.5 a_k; distance sign does not matter.
        for d in [0.0, 0.37, -0.37, 1.23] {
            let a = t.sensor_attenuation_at(d, 15.0).unwrap();
            for (k, rate) in [1.0f64, 1.5, 2.0, 2.5].iter().enumerate() {
                let want = (-rate * 1.5 * f64::abs(d)).exp();
                assert!(
                    (a[k] / want - 1.0).abs() < 1e-12,
                    "d {d} k {k}: {} vs {want}",
                    a[k]
                );
            }
        }
        // Beyond 2 m and 20 m/s: the edge node.
        let a = t.sensor_attenuation_at(3.0, 30.0).unwrap();
        assert!((a[0] / (-2.0f64 * 2.0).exp() - 1.0).abs() < 1e-12);
        assert!(table().sensor_attenuation_at(0.5, 15.0).is_none());
        // A malformed attenuation is named.
        let mut bad = table_with_attenuation();
        if let Some(a) = bad.sensor_attenuation.as_mut() {
            a.values.pop();
        }
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("sensor_attenuation.values"), "{e}");
        let mut bad = table_with_attenuation();
        if let Some(a) = bad.sensor_attenuation.as_mut() {
            a.values[3][2] = f64::NAN;
        }
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("node 3"), "{e}");
    }

    #[test]
    fn off_grid_is_flagged_not_extrapolated() {
        let t = table();
        let (f, flags) = t.factor(3.5, 25.0, 40e3);
        let codes: Vec<_> = flags.iter().map(|f| f.code).collect();
        assert_eq!(
            codes,
            vec![
                FlagCode::ImpactOutOfRange,
                FlagCode::SpeedOutOfRange,
                FlagCode::LoadOutOfRange
            ]
        );
        // Edge value, not a linear extrapolation.
        let edge = 4.0 * 2.0 * 1.0;
        assert!((f[0] - edge).abs() < 1e-12, "{}", f[0]);
    }

    #[test]
    fn json_round_trip_and_validation() {
        let t = table();
        let back = CorrectionTable::from_json(&t.to_json()).unwrap();
        assert_eq!(back.provenance, t.provenance);
        assert_eq!(back.positions_m, t.positions_m);
        // serde_json's default float parser may differ from the shortest repr by one ulp.
        for (a, b) in back.factors.iter().zip(&t.factors) {
            for k in 0..4 {
                assert!(
                    (a[k] - b[k]).abs() <= 4.0 * f64::EPSILON * b[k].abs(),
                    "{a:?} vs {b:?}"
                );
            }
        }
        let mut bad = t.clone();
        bad.factors.pop();
        assert!(bad.validate().is_err());
        let mut bad = t;
        bad.speeds_mps = vec![20.0, 10.0];
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("speeds_mps"));
    }
}
