//! Wheel-side inputs of the contact: the wheel-centre trajectory over a flat (lower envelope of
//! the worn profile on a flat rail, so flat edges give arcs) and combined wheel/rail roughness.

use flatd_types::{FlatShape, FlatSpec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::TwinError;

/// Drop of the wheel centre towards the rail, tabulated against the rotation angle of the flat
/// centre away from the contact point.
#[derive(Debug, Clone)]
pub struct FlatProfile {
    /// Half angle of the flat, rad.
    half_angle_rad: f64,
    /// Table step, rad.
    step_rad: f64,
    /// Drop, m, at psi = -half_angle + i * step.
    drop_m: Vec<f64>,
    /// Depth of the profile (raw, not the envelope), m.
    pub depth_m: f64,
}

impl FlatProfile {
    /// Builds the centre-drop table for `spec` on a wheel of `radius_m`. Errors name the bad
    /// parameter.
    pub fn new(spec: &FlatSpec, radius_m: f64) -> Result<Self, TwinError> {
        let circ = 2.0 * std::f64::consts::PI * radius_m;
        if !(spec.length_m.is_finite() && spec.length_m > 0.0 && spec.length_m < circ / 4.0) {
            return Err(TwinError::invalid(
                "flat.length_m",
                spec.length_m,
                &format!(
                    "must be above 0 and below a quarter of the wheel circumference {circ:.3} m"
                ),
            ));
        }
        if !spec.angle_rad.is_finite() {
            return Err(TwinError::invalid(
                "flat.angle_rad",
                spec.angle_rad,
                "must be finite",
            ));
        }
        let chord = FlatSpec::chord_depth_m(spec.length_m, radius_m);
        let depth = spec.depth_or_chord_m(radius_m);
        if !(depth.is_finite() && depth >= 0.0 && depth < 0.05 * radius_m) {
            return Err(TwinError::invalid(
                "flat.depth_m",
                depth,
                "must be 0 or more and below 5 % of the radius",
            ));
        }
        let wear = match spec.shape {
            FlatShape::New => 0.0,
            FlatShape::Rounded => 1.0,
            FlatShape::Intermediate { wear } => {
                if !(0.0..=1.0).contains(&wear) {
                    return Err(TwinError::invalid("flat.wear", wear, "must lie in 0 to 1"));
                }
                wear
            }
        };
        let alpha = spec.length_m / (2.0 * radius_m);
        // A new flat has the chord's depth whatever is written; intermediate stages scale the
        // chord shape to the requested depth so that the blend keeps it.
        let is_new = matches!(spec.shape, FlatShape::New);
        let depth = if is_new { chord } else { depth };
        let new_scale = if is_new || chord <= 0.0 {
            1.0
        } else {
            depth / chord
        };
        // Radius of the worn profile at wheel angle phi in [-alpha, alpha].
        let r_of = |phi: f64| -> f64 {
            let r_new = radius_m * alpha.cos() / phi.cos();
            let new_deficit = (radius_m - r_new) * new_scale;
            let s = radius_m * phi;
            let round_deficit =
                0.5 * depth * (1.0 + (2.0 * std::f64::consts::PI * s / spec.length_m).cos());
            radius_m - ((1.0 - wear) * new_deficit + wear * round_deficit)
        };
        let n_tab = 801usize;
        let n_phi = 1601usize;
        let step = 2.0 * alpha / (n_tab - 1) as f64;
        let phis: Vec<(f64, f64)> = (0..n_phi)
            .map(|j| {
                let phi = -alpha + 2.0 * alpha * j as f64 / (n_phi - 1) as f64;
                (phi, r_of(phi))
            })
            .collect();
        let mut drop_m = Vec::with_capacity(n_tab);
        for i in 0..n_tab {
            let psi = -alpha + step * i as f64;
            // Outside the flat the profile is the nominal circle: its best point is the nearer edge.
            let mut h = radius_m * (alpha - psi.abs()).cos();
            for &(phi, r) in &phis {
                h = h.max(r * (phi - psi).cos());
            }
            drop_m.push((radius_m - h).max(0.0));
        }
        Ok(Self {
            half_angle_rad: alpha,
            step_rad: step,
            drop_m,
            depth_m: depth,
        })
    }

    /// Centre drop, m, when the flat centre is `psi_rad` (wrapped to (-pi, pi]) from the contact.
    pub fn drop_at(&self, psi_rad: f64) -> f64 {
        let psi = wrap_pi(psi_rad);
        if psi.abs() >= self.half_angle_rad {
            return 0.0;
        }
        let u = (psi + self.half_angle_rad) / self.step_rad;
        let i = (u.floor() as usize).min(self.drop_m.len() - 2);
        let f = u - i as f64;
        self.drop_m[i] * (1.0 - f) + self.drop_m[i + 1] * f
    }

    /// Largest centre drop, m.
    pub fn max_drop_m(&self) -> f64 {
        self.drop_m.iter().cloned().fold(0.0, f64::max)
    }

    /// Half angle of the flat, rad.
    pub fn half_angle_rad(&self) -> f64 {
        self.half_angle_rad
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let tau = 2.0 * std::f64::consts::PI;
    let mut b = a.rem_euclid(tau);
    if b > std::f64::consts::PI {
        b -= tau;
    }
    b
}

/// Roughness spectrum: one-third-octave levels, dB re 1 um, by centre wavelength.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RoughnessSpectrum {
    /// The ISO 3095:2013 rail-roughness limit spectrum (the reference-track limit also used in
    /// the TSI Noise), taken as a typical combined wheel/rail roughness. Levels as recalled,
    /// domain knowledge [K]: verify against the standard before relying on absolute levels.
    #[default]
    Iso3095Limit,
}

/// ISO 3095:2013 limit, (wavelength cm, level dB re 1 um), 63 cm down to 0.315 cm.
const ISO3095: [(f64, f64); 24] = [
    (63.0, 17.1),
    (50.0, 17.1),
    (40.0, 17.1),
    (31.5, 15.0),
    (25.0, 13.0),
    (20.0, 11.0),
    (16.0, 9.0),
    (12.5, 7.0),
    (10.0, 4.9),
    (8.0, 2.9),
    (6.3, 0.9),
    (5.0, -1.1),
    (4.0, -3.2),
    (3.15, -5.0),
    (2.5, -5.6),
    (2.0, -6.2),
    (1.6, -6.8),
    (1.25, -7.4),
    (1.0, -8.0),
    (0.8, -8.6),
    (0.63, -9.2),
    (0.5, -9.8),
    (0.4, -10.4),
    (0.315, -11.0),
];

/// Combined wheel/rail roughness of one wheel run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoughnessSpec {
    /// Spectrum.
    #[serde(default)]
    pub spectrum: RoughnessSpectrum,
    /// Level offset added to every band, dB (0 = the spectrum as tabulated).
    #[serde(default)]
    pub offset_db: f64,
    /// Seed of the random phases and wavenumbers.
    #[serde(default)]
    pub seed: u64,
    /// Shortest wavelength kept, m. Shorter roughness is filtered by the contact patch
    /// (about 1 cm long); default 0.01 m.
    #[serde(default = "default_min_wl")]
    pub min_wavelength_m: f64,
    /// Longest wavelength kept, m; default 0.5 m.
    #[serde(default = "default_max_wl")]
    pub max_wavelength_m: f64,
    /// Half length of the contact patch for the contact filter, m: each band is attenuated by
    /// |sin(k a) / (k a)|, the averaging of the roughness over the patch length (a 1-D
    /// simplification of Remington's contact filter). Default 0.006 m; 0 disables it.
    #[serde(default = "default_patch")]
    pub contact_filter_half_length_m: f64,
    /// Evaluate the contact filter at each component's own wavenumber instead of at its
    /// one-third-octave band's centre (the default, `false`, with which the shipped models were
    /// made). At the band centre the filter's zeros (wavelength 2a / n: 12, 6, 4 mm for a =
    /// 6 mm) empty whole bands, which leaves gaps a sixth of an octave wide in the spectrum
    /// that move with the speed; per component the filter is the same function of wavenumber
    /// but its zeros fall on single wavenumbers, so band levels vary smoothly with the speed.
    #[serde(default)]
    pub contact_filter_per_component: bool,
}

fn default_patch() -> f64 {
    0.006
}

fn default_min_wl() -> f64 {
    0.01
}
fn default_max_wl() -> f64 {
    0.5
}

impl Default for RoughnessSpec {
    fn default() -> Self {
        Self {
            spectrum: RoughnessSpectrum::default(),
            offset_db: 0.0,
            seed: 0,
            min_wavelength_m: default_min_wl(),
            max_wavelength_m: default_max_wl(),
            contact_filter_half_length_m: default_patch(),
            contact_filter_per_component: false,
        }
    }
}

/// A roughness realisation: a sum of sinusoids, a few per third-octave band with random
/// wavenumber inside the band and random phase, so that each band carries its tabulated RMS.
#[derive(Debug, Clone)]
pub struct Roughness {
    comps: Vec<(f64, f64, f64)>, // (amplitude m, wavenumber rad/m, phase rad)
}

impl Roughness {
    /// Per-band sinusoid count.
    const PER_BAND: usize = 4;

    /// Realises `spec`, validating it.
    pub fn new(spec: &RoughnessSpec) -> Result<Self, TwinError> {
        if !(spec.offset_db.is_finite() && spec.offset_db.abs() <= 60.0) {
            return Err(TwinError::invalid(
                "roughness.offset_db",
                spec.offset_db,
                "allowed -60 to 60 dB",
            ));
        }
        if !(spec.contact_filter_half_length_m.is_finite()
            && (0.0..=0.02).contains(&spec.contact_filter_half_length_m))
        {
            return Err(TwinError::invalid(
                "roughness.contact_filter_half_length_m",
                spec.contact_filter_half_length_m,
                "allowed 0 to 0.02 m",
            ));
        }
        if !(spec.min_wavelength_m > 0.0 && spec.min_wavelength_m < spec.max_wavelength_m) {
            return Err(TwinError::invalid(
                "roughness.min_wavelength_m",
                spec.min_wavelength_m,
                "must be above 0 and below max_wavelength_m",
            ));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x0005_eed0_fa11);
        let mut comps = Vec::new();
        let band = 2f64.powf(1.0 / 6.0);
        for &(wl_cm, level_db) in &ISO3095 {
            let wl = wl_cm * 1e-2;
            if wl < spec.min_wavelength_m * 0.999 || wl > spec.max_wavelength_m * 1.001 {
                continue;
            }
            let filter = |wl: f64| {
                let ka = 2.0 * std::f64::consts::PI / wl * spec.contact_filter_half_length_m;
                if ka > 0.0 {
                    (ka.sin() / ka).abs()
                } else {
                    1.0
                }
            };
            let rms = 1e-6 * 10f64.powf((level_db + spec.offset_db) / 20.0);
            let amp = rms * (2.0 / Self::PER_BAND as f64).sqrt();
            let amp_centre = amp * filter(wl);
            for _ in 0..Self::PER_BAND {
                let u: f64 = rng.random_range(-1.0..1.0);
                let wl_i = wl * band.powf(u);
                let phase: f64 = rng.random_range(0.0..2.0 * std::f64::consts::PI);
                let a = if spec.contact_filter_per_component {
                    amp * filter(wl_i)
                } else {
                    amp_centre
                };
                comps.push((a, 2.0 * std::f64::consts::PI / wl_i, phase));
            }
        }
        Ok(Self { comps })
    }

    /// Roughness height at track position `x_m`, m (positive = material added, raises the wheel).
    #[inline]
    pub fn at(&self, x_m: f64) -> f64 {
        self.comps
            .iter()
            .map(|&(a, k, p)| a * (k * x_m + p).sin())
            .sum()
    }

    /// Total RMS, m.
    pub fn rms_m(&self) -> f64 {
        (self.comps.iter().map(|c| 0.5 * c.0 * c.0).sum::<f64>()).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_flat_centre_drop_is_the_chord_depth_with_edge_arcs() {
        // Reference: chord geometry, d = R - sqrt(R^2 - L^2/4); over the flat the centre pivots
        // on the edges: drop(psi) = R (1 - cos(alpha - |psi|)) (Pieringer et al. 2014).
        let r = 0.46;
        let spec = FlatSpec {
            shape: FlatShape::New,
            length_m: 0.05,
            depth_m: None,
            angle_rad: 0.0,
        };
        let p = FlatProfile::new(&spec, r).unwrap();
        let d = FlatSpec::chord_depth_m(0.05, r);
        // Table step 1.4e-4 rad over a chord: error below 0.5 % of the depth.
        assert!(
            (p.drop_at(0.0) / d - 1.0).abs() < 5e-3,
            "{} vs {d}",
            p.drop_at(0.0)
        );
        let a = p.half_angle_rad();
        let psi = 0.5 * a;
        let want = r * (1.0 - (a - psi).cos());
        assert!(
            (p.drop_at(psi) - want).abs() < 0.01 * d,
            "{} vs {want}",
            p.drop_at(psi)
        );
        assert_eq!(p.drop_at(1.1 * a), 0.0);
    }

    #[test]
    fn rounded_flat_envelope_is_shallower_than_or_equal_to_the_profile() {
        let r = 0.46;
        let spec = FlatSpec {
            shape: FlatShape::Rounded,
            length_m: 0.06,
            depth_m: Some(0.35e-3),
            angle_rad: 0.0,
        };
        let p = FlatProfile::new(&spec, r).unwrap();
        // Reference: the profile itself. Its centre stays convex (deficit curvature
        // 2 pi^2 d / L^2 = 1.9 1/m < 1/R = 2.17 1/m), so the envelope touches it there: drop = d.
        assert!(
            (p.drop_at(0.0) - 0.35e-3).abs() < 0.02e-3,
            "{}",
            p.drop_at(0.0)
        );
        assert!(p.max_drop_m() <= 0.35e-3 * 1.001);
    }

    #[test]
    fn per_component_contact_filter_has_no_empty_band() {
        // Reference: the filter |sin(ka)/(ka)| itself. With a = 6 mm its third zero is at 4 mm,
        // the centre of a table band: evaluated at the band centre it empties that band
        // (amplitude ~1e-16 of the unfiltered), per component it keeps the band's components
        // at their own attenuation, whose RMS over the band's sixth-octave spread is 3-15 %
        // (the neighbouring 5 mm band's centre value is 12.6 %).
        let base = RoughnessSpec {
            seed: 5,
            min_wavelength_m: 0.00315,
            ..Default::default()
        };
        let centre = Roughness::new(&base).unwrap();
        let per = Roughness::new(&RoughnessSpec {
            contact_filter_per_component: true,
            ..base.clone()
        })
        .unwrap();
        let raw = Roughness::new(&RoughnessSpec {
            contact_filter_half_length_m: 0.0,
            ..base.clone()
        })
        .unwrap();
        assert_eq!(centre.comps.len(), per.comps.len());
        let band_rms = |r: &Roughness, wl: f64| -> f64 {
            let k0 = 2.0 * std::f64::consts::PI / wl;
            let b = 2f64.powf(1.0 / 6.0) * 1.0001;
            (r.comps
                .iter()
                .filter(|c| c.1 >= k0 / b && c.1 <= k0 * b)
                .map(|c| 0.5 * c.0 * c.0)
                .sum::<f64>())
            .sqrt()
        };
        for ((c, p), w) in centre.comps.iter().zip(&per.comps).zip(&raw.comps) {
            // The same wavenumbers and phases (common random numbers); only amplitudes differ,
            // each at most the unfiltered one.
            assert_eq!((c.1, c.2), (p.1, p.2));
            assert_eq!((c.1, c.2), (w.1, w.2));
            assert!(p.0 <= w.0 * (1.0 + 1e-12));
        }
        let r4 = band_rms(&raw, 0.004);
        assert!(band_rms(&centre, 0.004) < 1e-6 * r4);
        let p4 = band_rms(&per, 0.004) / r4;
        assert!((0.03..0.15).contains(&p4), "{p4}");
        // Where the filter varies slowly over a band (5 cm: ka 0.67-0.85, |sinc| 0.93-0.88) the
        // two agree.
        let p50 = band_rms(&per, 0.05) / band_rms(&centre, 0.05);
        assert!((p50 - 1.0).abs() < 0.02, "{p50}");
    }

    #[test]
    fn roughness_rms_matches_band_levels() {
        let spec = RoughnessSpec {
            seed: 3,
            contact_filter_half_length_m: 0.0,
            ..Default::default()
        };
        let r = Roughness::new(&spec).unwrap();
        let want: f64 = ISO3095
            .iter()
            .filter(|b| b.0 * 1e-2 >= 0.01 * 0.999 && b.0 * 1e-2 <= 0.5 * 1.001)
            .map(|b| (1e-6 * 10f64.powf(b.1 / 20.0)).powi(2))
            .sum::<f64>()
            .sqrt();
        // Amplitudes are set from the band RMS exactly.
        assert!((r.rms_m() / want - 1.0).abs() < 1e-12);
        // A long sample's RMS agrees with the nominal within 10 % (finite number of sinusoids).
        let n = 200_000;
        let s: f64 = (0..n).map(|i| r.at(i as f64 * 1e-3).powi(2)).sum::<f64>() / n as f64;
        assert!(
            (s.sqrt() / want - 1.0).abs() < 0.1,
            "{} vs {want}",
            s.sqrt()
        );
    }
}
