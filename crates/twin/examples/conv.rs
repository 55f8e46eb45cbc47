//! Convergence and artefact study: Mazilu-case impact peak versus time step, element length and
//! track margin; element-passing component of a smooth wheel's contact force per load model.
use flatd_twin::*;
use flatd_types::{FlatShape, FlatSpec, Side, Site};
use rustfft::{num_complex::Complex64, FftPlanner};

fn amp_at(x: &[f64], fs: f64, f0: f64) -> f64 {
    // Hann-windowed single-bin DFT amplitude at f0 (amplitude of a sinusoid).
    let n = x.len();
    let mean = x.iter().sum::<f64>() / n as f64;
    let mut re = 0.0;
    let mut im = 0.0;
    let mut wsum = 0.0;
    for (i, v) in x.iter().enumerate() {
        let w = 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / (n - 1) as f64).cos();
        let ph = 2.0 * std::f64::consts::PI * f0 * i as f64 / fs;
        re += w * (v - mean) * ph.cos();
        im += w * (v - mean) * ph.sin();
        wsum += w;
    }
    2.0 * (re * re + im * im).sqrt() / wsum
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let _ = FftPlanner::<f64>::new();
    let _ = Complex64::new(0.0, 0.0);
    let site = Site::from_file("config/site-example.toml")?;
    let flat = FlatSpec {
        shape: FlatShape::Rounded,
        length_m: 0.06,
        depth_m: Some(0.35e-3),
        angle_rad: 0.0,
    };
    let what = std::env::args().nth(1).unwrap_or_default();
    if what == "conv" || what.is_empty() {
        let cases: Vec<(&str, TwinOptions)> = vec![
            ("default", TwinOptions::default()),
            (
                "dt/2",
                TwinOptions {
                    dt_s: TwinOptions::default().dt_s / 2.0,
                    ..Default::default()
                },
            ),
            (
                "dt*2",
                TwinOptions {
                    dt_s: TwinOptions::default().dt_s * 2.0,
                    ..Default::default()
                },
            ),
            (
                "Le 0.02",
                TwinOptions {
                    element_length_m: 0.02,
                    ..Default::default()
                },
            ),
            (
                "Le 0.06",
                TwinOptions {
                    element_length_m: 0.06,
                    ..Default::default()
                },
            ),
            (
                "margin 40",
                TwinOptions {
                    margin_bays: 40,
                    ..Default::default()
                },
            ),
            (
                "margin 4",
                TwinOptions {
                    margin_bays: 4,
                    ..Default::default()
                },
            ),
        ];
        for (name, o) in cases {
            for at in [SupportPoint::MidSpan, SupportPoint::OverSleeper] {
                let mut req = ImpactRequest::new(site.track.clone(), flat, 24.0, at);
                req.options = o;
                let t = std::time::Instant::now();
                let r = impact(&req)?;
                println!(
                    "{name:10} {at:?}: peak {:.2} kN ({:?})",
                    r.peak_contact_force_n / 1e3,
                    t.elapsed()
                );
            }
        }
    }
    if what == "ripple" || what.is_empty() {
        for ml in [
            MovingLoad::Point,
            MovingLoad::PointCorrected,
            MovingLoad::Patch {
                half_length_m: 0.006,
            },
            MovingLoad::PatchCorrected {
                half_length_m: 0.006,
            },
            MovingLoad::Spread {
                half_length_m: 0.01,
            },
        ] {
            let o = TwinOptions {
                moving_load: ml,
                ..Default::default()
            };
            let model = TwinModel::new(&site, &o)?;
            let v = 20.0;
            let r = model.run_wheel(&model.default_run(Side::Left, v))?;
            // Zone part only.
            let f: Vec<f64> = r
                .contact_force_n
                .iter()
                .enumerate()
                .filter(|(k, _)| (0.0..=5.4).contains(&r.wheel_position_m(r.time_ns(*k))))
                .map(|(_, f)| *f)
                .collect();
            let fe = v / 0.04;
            let fsl = v / 0.6;
            // Sensor 1 acceleration at the element-passing frequency and between harmonics.
            let a: Vec<f64> = r.accel_mps2[1].iter().map(|x| *x as f64).collect();
            println!(
                "   accel at fe {:.3}, 1.5fe {:.3}, 2fe {:.3}, 3fe {:.3} m/s2",
                amp_at(&a, r.fs_hz, fe),
                amp_at(&a, r.fs_hz, 1.5 * fe),
                amp_at(&a, r.fs_hz, 2.0 * fe),
                amp_at(&a, r.fs_hz, 3.0 * fe)
            );
            let amax = r
                .accel_mps2
                .iter()
                .map(|c| c.iter().fold(0f32, |m, x| m.max(x.abs())))
                .collect::<Vec<_>>();
            println!(
                "{ml:?}: element-passing {:.1} Hz amp {:.2} N ({:.4} %), 2x {:.2} N, sleeper-passing {:.1} Hz amp {:.1} N, mean {:.2}, accel max {:?}",
                fe,
                amp_at(&f, r.fs_hz, fe),
                100.0 * amp_at(&f, r.fs_hz, fe) / r.static_load_n,
                amp_at(&f, r.fs_hz, 2.0 * fe),
                fsl,
                amp_at(&f, r.fs_hz, fsl),
                r.mean_contact_force_n,
                amax
            );
        }
    }
    Ok(())
}
