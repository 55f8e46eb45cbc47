//! The site's transfer accelerance for the DSP's strike-force deconvolution
//! ([`flatd_dsp::strike`]), from the twin's FE track of the site: the same rail, pads,
//! sleepers, ballast and mesh that the twin simulates, in the frequency domain.

#![allow(clippy::needless_range_loop)]

use std::fmt;

use flatd_dsp::{StrikeOptions, StrikeTransfer};
use flatd_twin::analysis::dynamic_stiffness;
use flatd_twin::band::BandLdl;
use flatd_twin::track::TrackFe;
use flatd_twin::{TwinError, TwinModel, TwinOptions};
use flatd_types::Site;
use rustfft::num_complex::Complex64;

/// The site's transfer accelerance by reciprocity. The FE track's dynamic stiffness
/// `A(w) = K + i w C - w^2 M` is complex symmetric, so the response at sensor `s` to a unit
/// force at `x` equals the response at `x` to a unit force at `s`:
/// `e_s^T A^-1 e_x = e_x^T A^-1 e_s`. At construction `A` is factorised once per frequency of
/// the strike analysis' band and solved once for a unit force at each of the site's sensor
/// positions; a strike's accelerance is then the load point's shape-function weights applied
/// to those stored fields (four multiply-adds per frequency and sensor) instead of a banded
/// solve per frequency. The two rails share the site's track, so sensors at the same position
/// on both rails share one field.
pub struct TwinStrikeTransfer {
    fe: TrackFe,
    freqs_hz: Vec<f64>,
    /// Sensor positions with a stored field, m.
    sensor_x_m: Vec<f64>,
    /// `fields[p][j * n_dof + dof]`: displacement per unit force at `sensor_x_m[p]`, frequency
    /// `j`.
    fields: Vec<Vec<Complex64>>,
    /// `static_fields[p][dof]`: static displacement per unit force at `sensor_x_m[p]` (the
    /// stiffness alone), for the influence lines of the DSP's load fit.
    static_fields: Vec<Vec<f64>>,
    site_id: String,
}

impl fmt::Debug for TwinStrikeTransfer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TwinStrikeTransfer")
            .field("site", &self.site_id)
            .field("n_dof", &self.fe.n_dof)
            .field("frequencies", &self.freqs_hz.len())
            .field("sensor_x_m", &self.sensor_x_m)
            .finish()
    }
}

impl TwinStrikeTransfer {
    /// Builds the site's FE track (the twin's default mesh), factorises it on the frequency
    /// grid `opts` needs at the site's sample rate and stores the field of a unit force at
    /// each sensor position (for the example site about 0.08 s and 14 MB: 318 frequencies x
    /// 918 DOFs x 3 sensor positions).
    pub fn new(site: &Site, opts: &StrikeOptions) -> Result<Self, TwinError> {
        opts.validate(site.fs_hz)
            .map_err(|reason| TwinError::InvalidParameter {
                parameter: "strike options".into(),
                value: format!("{opts:?}"),
                reason,
            })?;
        let model = TwinModel::new(site, &TwinOptions::default())?;
        let fe = model.track_fe().clone();
        let freqs_hz = opts.frequencies_hz(site.fs_hz);
        let mut sensor_x_m: Vec<f64> = Vec::new();
        for s in &site.sensors {
            if !sensor_x_m.contains(&s.position_m) {
                sensor_x_m.push(s.position_m);
            }
        }
        let (x0, x1) = fe.extent_m();
        let at = sensor_x_m
            .iter()
            .map(|&x| {
                fe.locate(x).map(|p| fe.weights(p)).ok_or_else(|| {
                    TwinError::invalid(
                        "sensor position_m",
                        x,
                        &format!("off the site's modelled track ({x0:.3} to {x1:.3} m)"),
                    )
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let n = fe.n_dof;
        let mut fields = vec![vec![Complex64::new(0.0, 0.0); freqs_hz.len() * n]; at.len()];
        for (j, &f) in freqs_hz.iter().enumerate() {
            let ldl = BandLdl::new(&dynamic_stiffness(&fe, f)).map_err(|e| {
                TwinError::Numerical(format!(
                    "site `{}`: dynamic stiffness singular at DOF {} at {f} Hz",
                    site.id, e.row
                ))
            })?;
            for (p, (dofs, wts)) in at.iter().enumerate() {
                let u = &mut fields[p][j * n..(j + 1) * n];
                for q in 0..4 {
                    u[dofs[q]] += Complex64::new(wts[q], 0.0);
                }
                ldl.solve_in_place(u);
            }
        }
        // Static: the stiffness alone (no mass, no damping at zero frequency).
        let ldl = BandLdl::new(&dynamic_stiffness(&fe, 0.0)).map_err(|e| {
            TwinError::Numerical(format!(
                "site `{}`: static stiffness singular at DOF {}",
                site.id, e.row
            ))
        })?;
        let static_fields = at
            .iter()
            .map(|(dofs, wts)| {
                let mut u = vec![Complex64::new(0.0, 0.0); n];
                for q in 0..4 {
                    u[dofs[q]] += Complex64::new(wts[q], 0.0);
                }
                ldl.solve_in_place(&mut u);
                u.into_iter().map(|z| z.re).collect()
            })
            .collect();
        Ok(Self {
            fe,
            freqs_hz,
            sensor_x_m,
            fields,
            static_fields,
            site_id: site.id.clone(),
        })
    }

    /// The shape-function weights of a load point, or an error naming the model's extent.
    fn load_weights(&self, x_load_m: f64) -> Result<([usize; 4], [f64; 4]), String> {
        let (x0, x1) = self.fe.extent_m();
        self.fe
            .locate(x_load_m)
            .map(|p| self.fe.weights(p))
            .ok_or_else(|| {
                format!(
                    "load point at {x_load_m:.3} m lies off the site's modelled track ({x0:.3} to {x1:.3} m)"
                )
            })
    }

    /// Which stored field belongs to the sensor at `x_m`.
    fn sensor_index(&self, x_m: f64) -> Result<usize, String> {
        self.sensor_x_m
            .iter()
            .position(|p| *p == x_m)
            .ok_or_else(|| {
                format!(
                    "sensor at {x_m:.3} m is not one of the site's sensor positions {:?}",
                    self.sensor_x_m
                )
            })
    }

    /// The accelerance by a banded solve per frequency for a unit force at `x_load_m` (no
    /// reciprocity): the reference [`StrikeTransfer::accelerance`] is checked against.
    #[cfg(test)]
    fn accelerance_direct(&self, x_load_m: f64, x_sensor_m: f64) -> Vec<Complex64> {
        let (dofs, wts) = self.fe.weights(self.fe.locate(x_load_m).unwrap());
        let (sd, sw) = self.fe.weights(self.fe.locate(x_sensor_m).unwrap());
        self.freqs_hz
            .iter()
            .map(|&f| {
                let w = 2.0 * std::f64::consts::PI * f;
                let ldl = BandLdl::new(&dynamic_stiffness(&self.fe, f)).unwrap();
                let mut rhs = vec![Complex64::new(0.0, 0.0); self.fe.n_dof];
                for q in 0..4 {
                    rhs[dofs[q]] += Complex64::new(wts[q], 0.0);
                }
                ldl.solve_in_place(&mut rhs);
                let u: Complex64 = (0..4).map(|q| rhs[sd[q]] * sw[q]).sum();
                -w * w * u
            })
            .collect()
    }
}

impl StrikeTransfer for TwinStrikeTransfer {
    fn frequencies_hz(&self) -> &[f64] {
        &self.freqs_hz
    }

    fn accelerance(
        &self,
        x_load_m: f64,
        x_sensors_m: &[f64],
        out: &mut [Vec<Complex64>],
    ) -> Result<(), String> {
        let (dofs, wts) = self.load_weights(x_load_m)?;
        let fields = x_sensors_m
            .iter()
            .map(|x| self.sensor_index(*x).map(|p| &self.fields[p]))
            .collect::<Result<Vec<_>, _>>()?;
        if out.len() != fields.len() || out.iter().any(|o| o.len() != self.freqs_hz.len()) {
            return Err(format!(
                "output for {} sensors x {} frequencies expected",
                fields.len(),
                self.freqs_hz.len()
            ));
        }
        let n = self.fe.n_dof;
        for (o, field) in out.iter_mut().zip(fields) {
            for (j, (&f, v)) in self.freqs_hz.iter().zip(o.iter_mut()).enumerate() {
                let w = 2.0 * std::f64::consts::PI * f;
                let u = &field[j * n..(j + 1) * n];
                let mut g = Complex64::new(0.0, 0.0);
                for q in 0..4 {
                    g += u[dofs[q]] * wts[q];
                }
                *v = -w * w * g;
            }
        }
        Ok(())
    }

    fn static_receptance(
        &self,
        x_load_m: f64,
        x_sensors_m: &[f64],
        out: &mut [f64],
    ) -> Result<(), String> {
        let (dofs, wts) = self.load_weights(x_load_m)?;
        if out.len() != x_sensors_m.len() {
            return Err(format!("output for {} sensors expected", x_sensors_m.len()));
        }
        for (o, x) in out.iter_mut().zip(x_sensors_m) {
            let u = &self.static_fields[self.sensor_index(*x)?];
            *o = (0..4).map(|q| u[dofs[q]] * wts[q]).sum();
        }
        Ok(())
    }
}

/// Sets the site's twin transfer on `an` with the default [`StrikeOptions`], so that its
/// records carry `strike_force_n`: what every analyzer of the product (operation, data sets,
/// the diagnosis' product chain) runs with.
pub fn attach(an: &mut flatd_dsp::Analyzer, site: &Site) -> Result<(), StrikeSetupError> {
    let opts = StrikeOptions::default();
    let tr = TwinStrikeTransfer::new(site, &opts)?;
    an.set_strike_transfer(std::sync::Arc::new(tr), opts)?;
    Ok(())
}

/// Why the strike transfer could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum StrikeSetupError {
    /// The site's FE track could not be built or factorised.
    #[error("strike transfer: {0}")]
    Twin(#[from] TwinError),
    /// The analyzer refused it.
    #[error(transparent)]
    Dsp(#[from] flatd_dsp::DspError),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{generate_dataset, DatasetOptions};

    fn site() -> Site {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml");
        Site::from_file(&p).unwrap()
    }

    /// Through the operational DSP on twin bogies (the data set's draws: three flat shapes,
    /// 10-100 mm, 20-120 km/h, the site's loads, roughness, 0.2-2 m/s^2 noise, the DSP's own
    /// impact positions and times), the deconvolved force follows the twin's contact force.
    /// Measured 24 Dec on this draw: see the printed figures and `docs/model.md`. Since
    /// session 30 also the strike's unloading, on the 8 strikes over twice the load: ln
    /// (unloading / static load) median 0.029, 90th percentile |.| 0.074.
    #[test]
    fn strike_force_follows_the_twin_contact_force() {
        let site = site();
        let opts = DatasetOptions {
            n: 40,
            seed: 11,
            healthy_fraction: 0.0,
            ..DatasetOptions::default()
        };
        let ds = generate_dataset(&site, None, &opts, &|_, _| {}).unwrap();
        let mut errs: Vec<f64> = Vec::new();
        let mut missing = 0;
        for r in ds
            .rows
            .iter()
            .filter(|r| r.impact_detected && r.flat.is_some() && !r.features_clipped)
        {
            let dyn_n = r.peak_contact_force_n - r.static_load_n;
            match r.strike_force_n {
                Some(f) => errs.push((f.max(100.0) / dyn_n).ln()),
                None => missing += 1,
            }
        }
        errs.sort_by(f64::total_cmp);
        let n = errs.len();
        assert!(n >= 15, "only {n} flat wheels with an unclipped strike");
        assert_eq!(missing, 0, "{missing} detected strikes without a force");
        let med = errs[n / 2];
        let mut abs: Vec<f64> = errs.iter().map(|e| e.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let (mad, p90) = (abs[n / 2], abs[(9 * n) / 10]);
        eprintln!("{n} strikes: ln(estimate / true dynamic force) median {med:.3}, median |.| {mad:.3}, 90th percentile |.| {p90:.3}");
        // A force off by 10 % in the median strike, by 35 % in the 90th percentile one.
        assert!(
            med.abs() < 0.10 && mad < 0.10 && p90 < 0.35,
            "median {med:.3}, median |.| {mad:.3}, p90 {p90:.3}"
        );
        // The strike's unloading: a wheel whose strike is over twice its load has lost
        // contact before it (on the seed-1 training set such wheels' unloading is 1.6-6 %
        // high, 3.4-4.1 % scatter: docs/model.md, session 30), so its unloading reads its
        // static load. A reading off by 8 % in the median wheel or 15 % in the 90th
        // percentile one fails.
        let mut unl: Vec<f64> = ds
            .rows
            .iter()
            .filter(|r| {
                r.impact_detected
                    && r.flat.is_some()
                    && !r.features_clipped
                    && r.peak_contact_force_n > 3.0 * r.static_load_n
            })
            .map(|r| {
                let u = r
                    .strike_unloading_n
                    .expect("an unloading with every strike force");
                (u.max(100.0) / r.static_load_n).ln()
            })
            .collect();
        unl.sort_by(f64::total_cmp);
        let m = unl.len();
        assert!(m >= 5, "only {m} strikes over twice the load");
        let umed = unl[m / 2];
        let mut uabs: Vec<f64> = unl.iter().map(|e| e.abs()).collect();
        uabs.sort_by(f64::total_cmp);
        let up90 = uabs[(9 * m) / 10];
        eprintln!("{m} strikes over twice the load: ln(unloading / static load) median {umed:.3}, 90th percentile |.| {up90:.3}");
        assert!(
            umed.abs() < 0.08 && up90 < 0.15,
            "unloading: median {umed:.3}, p90 {up90:.3}"
        );
    }

    #[test]
    fn a_load_point_off_the_model_is_named() {
        let site = site();
        let opts = StrikeOptions::default();
        let tr = TwinStrikeTransfer::new(&site, &opts).unwrap();
        assert_eq!(
            tr.frequencies_hz().len(),
            opts.frequencies_hz(site.fs_hz).len()
        );
        let mut out = vec![vec![Complex64::new(0.0, 0.0); tr.frequencies_hz().len()]; 1];
        let e = tr.accelerance(-40.0, &[2.1], &mut out).unwrap_err();
        assert!(
            e.contains("load point at -40.000 m") && e.contains("off the site's modelled track"),
            "{e}"
        );
        // At the sensor itself the accelerance is the point accelerance: finite, non-zero.
        tr.accelerance(2.1, &[2.1], &mut out).unwrap();
        assert!(out[0]
            .iter()
            .all(|c| c.norm().is_finite() && c.norm() > 0.0));
        let e = tr.accelerance(2.0, &[2.2], &mut out).unwrap_err();
        assert!(
            e.contains("sensor at 2.200 m is not one of the site's sensor positions"),
            "{e}"
        );
    }

    /// Twin bogies (two axles 2.5 m apart, the site's loads drawn per wheel, 20-120 km/h,
    /// roughness, 0.2-2 m/s^2 noise) through the operational DSP: the static loads fitted
    /// with the FE track's influence lines follow the drawn loads, on healthy bogies and on
    /// bogies whose one axle carries two flats (the data sets' draw). The peak reading over
    /// the correction table's gain, which the fit replaced, was 9.5 % RMS off (bias +3.8 %)
    /// on 200 healthy wheels (seed 5) and 11.3 % (+3.1 %) on the 300 wheels of the held-out
    /// set (seed 2); the fit 6.0 % (-0.6 %) and 6.1 % (-0.7 %) (`docs/model.md`, session 24).
    #[test]
    fn fitted_static_loads_follow_the_twin_wheel_loads() {
        let site = site();
        for (healthy_fraction, bar) in [(1.0, 0.065), (0.0, 0.075)] {
            let opts = DatasetOptions {
                n: 48,
                seed: 11,
                healthy_fraction,
                ..DatasetOptions::default()
            };
            let ds = generate_dataset(&site, None, &opts, &|_, _| {}).unwrap();
            let errs: Vec<f64> = ds
                .rows
                .iter()
                .filter_map(|r| Some((r.static_load_est_n? / r.static_load_n).ln()))
                .collect();
            let n = errs.len();
            assert!(
                n + 2 >= ds.rows.len(),
                "only {n} of {} wheels weighed",
                ds.rows.len()
            );
            let bias = errs.iter().sum::<f64>() / n as f64;
            let rms = (errs.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
            eprintln!(
                "{n} wheels (healthy fraction {healthy_fraction}): ln(fitted / true static load) mean {bias:.4}, RMS {rms:.4}"
            );
            assert!(
                rms < bar && bias.abs() < 0.025,
                "healthy fraction {healthy_fraction}: RMS {rms:.4} (bar {bar}), bias {bias:.4}"
            );
        }
    }

    /// The stored-field (reciprocal) accelerance equals a solve for a unit force at the load
    /// point, at load points in a bay, over a sleeper and outside the instrumented zone.
    #[test]
    fn reciprocity_gives_the_direct_solve() {
        let site = site();
        let tr = TwinStrikeTransfer::new(&site, &StrikeOptions::default()).unwrap();
        let nf = tr.frequencies_hz().len();
        for (x, xs) in [(2.43, 2.1), (3.0, 3.3), (-1.2, 2.7), (6.9, 2.1)] {
            let mut out = vec![vec![Complex64::new(0.0, 0.0); nf]; 1];
            tr.accelerance(x, &[xs], &mut out).unwrap();
            let direct = tr.accelerance_direct(x, xs);
            let worst = out[0]
                .iter()
                .zip(&direct)
                .map(|(a, b)| (a - b).norm() / b.norm())
                .fold(0.0f64, f64::max);
            assert!(
                worst < 1e-8,
                "load {x} m, sensor {xs} m: relative difference {worst:e}"
            );
        }
    }
}
