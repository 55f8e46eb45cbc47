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
    /// How the speed correction depends on the strike's level (a shallow flat's features grow
    /// faster with the speed than a deep one's), applied after the factors. Absent in tables
    /// derived before it was added: the speed correction is then one factor per speed for
    /// every flat.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_level: Option<SpeedLevelMap>,
}

/// The level-dependent part of the speed correction, per speed node and feature:
///
/// `ln corrected = ln y + offset + slope (clamp(ln y, low, high) - centre)`,
///
/// with `y = raw / factor` (the position, speed and load factors of the table), interpolated
/// linearly between speed nodes and held at the grid's edges. Fitted on a family of flats:
/// each flat's `ln y` at the reference speed minus that at speed node `iv`, against its
/// `ln y` at `iv`. Between the family's weakest and strongest level (`low..high`) the map
/// follows the family; outside it the ratio is the edge's, not extrapolated. At the reference
/// node offset and slope are 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpeedLevelMap {
    /// `[peak, rms, pp1, pp2]` per speed node (the table's `speeds_mps`), in ln.
    pub offset: Vec<[f64; 4]>,
    /// Slope of the ln ratio against the ln level; above -1 (the map is increasing).
    pub slope: Vec<[f64; 4]>,
    /// Family's mean ln level at the node.
    pub centre: Vec<[f64; 4]>,
    /// Family's weakest ln level at the node.
    pub low: Vec<[f64; 4]>,
    /// Family's strongest ln level at the node.
    pub high: Vec<[f64; 4]>,
}

impl SpeedLevelMap {
    /// Ln of the map's ratio (corrected / y) at speed node `iv` for ln level `ln_y`.
    fn ln_ratio(&self, iv: usize, k: usize, ln_y: f64) -> f64 {
        let (lo, hi) = (self.low[iv][k], self.high[iv][k]);
        let u = ln_y.max(lo).min(hi);
        self.offset[iv][k] + self.slope[iv][k] * (u - self.centre[iv][k])
    }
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
        if let Some(m) = &self.speed_level {
            let nv = self.speeds_mps.len();
            for (name, v) in [
                ("offset", &m.offset),
                ("slope", &m.slope),
                ("centre", &m.centre),
                ("low", &m.low),
                ("high", &m.high),
            ] {
                if v.len() != nv {
                    return Err(DspError::Corrections(format!(
                        "`speed_level.{name}` has {} nodes for {nv} speeds",
                        v.len()
                    )));
                }
                if let Some(i) = v.iter().position(|f| f.iter().any(|x| !x.is_finite())) {
                    return Err(DspError::Corrections(format!(
                        "`speed_level.{name}` at speed node {i} is not finite: {:?}",
                        v[i]
                    )));
                }
            }
            for iv in 0..nv {
                for k in 0..4 {
                    // Finite, checked above.
                    if m.slope[iv][k] <= -1.0 || m.low[iv][k] > m.high[iv][k] {
                        return Err(DspError::Corrections(format!(
                            "`speed_level` at speed node {iv}, feature {k}: slope {} must be above -1 and low {} not above high {}",
                            m.slope[iv][k], m.low[iv][k], m.high[iv][k]
                        )));
                    }
                }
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

    /// Lower speed node and weight of the next for linear interpolation in speed, held at the
    /// grid's edges.
    fn speed_node(&self, speed_mps: f64) -> (usize, f64) {
        if self.speeds_mps.len() == 1 {
            return (0, 0.0);
        }
        let (i, w, _) = locate(&self.speeds_mps, speed_mps);
        (i, w)
    }

    /// Corrected features (raw / factor, then the level map when the table has one) and the
    /// flags of any axis the input lay off. When a flag is returned the correction was taken
    /// at the grid edge: callers withhold the result.
    pub fn apply(
        &self,
        raw: &FeatureSet,
        position_m: f64,
        speed_mps: f64,
        load_n: f64,
    ) -> (FeatureSet, Vec<QualityFlag>) {
        let (f, flags) = self.factor(position_m, speed_mps, load_n);
        let r = raw.to_array();
        let mut c = [r[0] / f[0], r[1] / f[1], r[2] / f[2], r[3] / f[3]];
        if let Some(m) = &self.speed_level {
            let (iv, wv) = self.speed_node(speed_mps);
            let nv = self.speeds_mps.len();
            for (k, ck) in c.iter_mut().enumerate() {
                if !(*ck > 0.0 && ck.is_finite()) {
                    continue;
                }
                let ln_y = ck.ln();
                let mut ln_r = 0.0;
                for (cv, w) in [(0, 1.0 - wv), (1, wv)] {
                    if w != 0.0 {
                        ln_r += w * m.ln_ratio((iv + cv).min(nv - 1), k, ln_y);
                    }
                }
                *ck *= ln_r.exp();
            }
        }
        (FeatureSet::from_array(c), flags)
    }

    /// The sensor attenuation `[peak, rms, pp1, pp2]` at `distance_m` from a sensor and
    /// `speed_mps`, interpolated linearly in its logarithm and held at the edges; `None` when
    /// the table has none.
    pub fn sensor_attenuation_at(&self, distance_m: f64, speed_mps: f64) -> Option<[f64; 4]> {
        let a = self.sensor_attenuation.as_ref()?;
        let nd = a.distances_m.len();
        let (id, wd, _) = locate(&a.distances_m, distance_m.abs());
        let (iv, wv) = self.speed_node(speed_mps);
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
            speed_level: None,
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

    /// A family whose features scale as v^2 for a weak flat and as v for a strong one (the
    /// ratio to the reference speed's level is a power of the level): the map, fitted exactly
    /// by such a family, takes each back to its reference level; beyond the family it keeps
    /// the edge's ratio; at the reference node it changes nothing.
    #[test]
    fn speed_level_map_follows_the_family_and_holds_its_edges() {
        let mut t = table();
        // Nodes 10 and 20 m/s; reference 20. A family level L at 10 m/s maps to L * r(L) at
        // 20 m/s with ln r = 0.5 - 0.25 (ln L - 2) (weak flats rise more with the speed).
        t.speed_level = Some(SpeedLevelMap {
            offset: vec![[0.5; 4], [0.0; 4]],
            slope: vec![[-0.25; 4], [0.0; 4]],
            centre: vec![[2.0; 4], [0.0; 4]],
            low: vec![[0.0; 4], [0.0; 4]],
            high: vec![[4.0; 4], [0.0; 4]],
        });
        t.validate().unwrap();
        let f = t.factor(2.0, 10.0, 50e3).0;
        for ln_y in [0.0f64, 1.0, 2.0, 3.5, 4.0, 5.0, -1.0] {
            let y = ln_y.exp();
            let raw = FeatureSet::from_array([y * f[0], y * f[1], y * f[2], y * f[3]]);
            let c = t.apply(&raw, 2.0, 10.0, 50e3).0.to_array();
            let u = ln_y.clamp(0.0, 4.0);
            let want = ln_y + 0.5 - 0.25 * (u - 2.0);
            assert!(
                (c[0].ln() - want).abs() < 1e-12,
                "ln y {ln_y}: {} vs {want}",
                c[0].ln()
            );
            // At the reference node the map is the identity.
            let f2 = t.factor(2.0, 20.0, 50e3).0;
            let raw2 = FeatureSet::from_array([y * f2[0], y * f2[1], y * f2[2], y * f2[3]]);
            let c2 = t.apply(&raw2, 2.0, 20.0, 50e3).0.to_array();
            assert!((c2[1] / y - 1.0).abs() < 1e-12);
        }
        // Halfway between the nodes the ln ratio is halfway.
        let f = t.factor(2.0, 15.0, 50e3).0;
        let raw = FeatureSet::from_array([f[0], f[1], f[2], f[3]]);
        let c = t.apply(&raw, 2.0, 15.0, 50e3).0.to_array();
        assert!(
            (c[2].ln() - 0.5 * (0.5 + 0.5)).abs() < 1e-12,
            "{}",
            c[2].ln()
        );
        // A decreasing map or a short vector is refused, by name.
        let mut bad = t.clone();
        bad.speed_level.as_mut().unwrap().slope[0][3] = -1.2;
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("slope"), "{e}");
        let mut bad = t.clone();
        bad.speed_level.as_mut().unwrap().high.pop();
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("speed_level.high"), "{e}");
        // JSON round trip keeps it; a table without it reads as before.
        let back = CorrectionTable::from_json(&t.to_json()).unwrap();
        assert!(back.speed_level.is_some());
        assert!(!table().to_json().contains("speed_level"));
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
