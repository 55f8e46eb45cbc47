//! Diagnostic for issue 8 (and the owner of `crates/dsp`): why the analyzer's speeds are off on
//! a site with a voided sleeper. One bogie (two axles, 2.2 m, both rails, the site's nominal
//! load) through the twin without roughness or flats, on the nominal test track and with zone
//! sleeper 2 (between the sensors at 0.9 and 1.5 m) or 4 (beyond the last sensors at 2.1 m)
//! voided, at 20, 26 and 30 m/s. Per sensor it prints when the leading wheel's quasi-static
//! signature peaks (zero-phase 4th-order Butterworth at the analyzer's cut-off 0.6 v / bay)
//! against the time the wheel is over the sensor, the speed of a straight line through the six
//! peak times, and what the operational DSP makes of the bogie (speed, origin time, offset,
//! trajectory residual). The one check: on the nominal track the peak-time line gives the true
//! speed within 1 % (the signature peaks where the wheel is). Measured figures in
//! `docs/discrepancy.md` ("DSP speed on a voided sleeper"):
//! `cargo test --release -p flatd-offline --test void_speed -- --ignored --nocapture` (about 10 s).
mod common;

use flatd_offline::diagnose::passages::{add_noise, run_all, superpose};
use flatd_offline::diagnose::{fast_twin_options, Effect, Sos};
use flatd_twin::{TwinModel, WheelResult};
use flatd_types::{SampleBlock, Side, Site};
use rand::SeedableRng;

/// `x` low-passed forward and backward (zero phase).
fn zero_phase_lp(x: &[f32], fc: f64, fs: f64) -> Vec<f32> {
    let s = Sos::butterworth_lp(4, fc, fs);
    let mut y = x.to_vec();
    s.apply(&mut y);
    y.reverse();
    s.apply(&mut y);
    y.reverse();
    y
}

/// The analyzer's axle tracks of one simulated passage (1.2 s of noise ahead, 0.5 s after,
/// 0.3 m/s^2 RMS, as the diagnosis' load calibration does).
fn dsp_axles(site: &Site, res: &[WheelResult], fs: f64) -> Vec<flatd_dsp::AxleTrack> {
    let lo = res.iter().map(|r| r.first_sample).min().unwrap_or(0);
    let hi = res
        .iter()
        .map(|r| r.first_sample + r.accel_mps2.first().map_or(0, |v| v.len()) as i64)
        .max()
        .unwrap_or(0);
    let start = lo - (1.2 * fs) as i64;
    let len = (hi - start) as usize + (0.5 * fs) as usize;
    let shifted: Vec<WheelResult> = res
        .iter()
        .map(|r| WheelResult {
            first_sample: r.first_sample - start,
            ..r.clone()
        })
        .collect();
    let mut ch = superpose(&shifted, 0, len, 0.0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for x in ch.iter_mut() {
        add_noise(x, 0.3, &mut rng);
    }
    let t_start = (start as f64 * 1e9 / fs).round() as i64;
    let mut an = flatd_dsp::Analyzer::new(site, None).expect("analyzer");
    let mut out = Vec::new();
    let mut i = 0;
    while i < len {
        let j = (i + 4096).min(len);
        let mut b = SampleBlock::empty(t_start + (i as f64 * 1e9 / fs).round() as i64, fs);
        for (d, s) in b.channels.iter_mut().zip(ch.iter()) {
            *d = s[i..j].to_vec();
        }
        if !an.push(&b).is_empty() {
            if let Some(p) = an.last_passage() {
                out = p.axles.clone();
            }
        }
        i = j;
    }
    if !an.finish().is_empty() {
        if let Some(p) = an.last_passage() {
            out = p.axles.clone();
        }
    }
    out
}

#[test]
#[ignore = "diagnostic print (one check on the nominal track): cargo test --release -p flatd-offline --test void_speed -- --ignored --nocapture"]
fn quasi_static_peaks_on_a_voided_sleeper() {
    let site = common::test_site();
    let opts = fast_twin_options();
    let fs = site.fs_hz;
    let bay = site.bays_m[0];
    let sites = [
        ("nominal", site.clone()),
        (
            "sleeper 2 x0.1",
            Effect::VoidedSleeper {
                sleeper: 2,
                ballast_factor: 0.1,
            }
            .apply_site(&site),
        ),
        (
            "sleeper 4 x0.128",
            Effect::VoidedSleeper {
                sleeper: 4,
                ballast_factor: 0.128,
            }
            .apply_site(&site),
        ),
    ];
    for (name, s) in sites {
        let model = TwinModel::new(&s, &opts).expect("twin");
        for v in [20.0f64, 26.0, 30.0] {
            let t_origin_ns = 1_000_000_000i64;
            let mut runs = Vec::new();
            for off in [0.0, 2.2] {
                for side in [Side::Left, Side::Right] {
                    let mut r = model.default_run(side, v);
                    r.t_at_origin_ns = t_origin_ns + (off / v * 1e9f64).round() as i64;
                    runs.push(r);
                }
            }
            let res = run_all(&model, &runs, 2).expect("runs");
            let fc = 0.6 * v / bay;
            let mut line = String::new();
            let mut pts: Vec<(f64, f64)> = Vec::new();
            // The leading axle's two wheels (runs 0 and 1), each on its rail's three sensors.
            for r in &res[..2] {
                for (k, &c) in r.sensor_channels.iter().enumerate() {
                    let Some(sensor) = site.sensors.iter().find(|s| s.channel == c) else {
                        continue;
                    };
                    let y = zero_phase_lp(&r.accel_mps2[k], fc, fs);
                    let (kb, peak) = y.iter().enumerate().fold((0, 0f32), |m, (i, &a)| {
                        if a.abs() > m.1.abs() {
                            (i, a)
                        } else {
                            m
                        }
                    });
                    let mut t_peak = (r.first_sample + kb as i64) as f64 / fs;
                    if kb > 0 && kb + 1 < y.len() {
                        let (a, b, c) =
                            (f64::from(y[kb - 1]), f64::from(y[kb]), f64::from(y[kb + 1]));
                        t_peak += 0.5 * (a - c) / (a - 2.0 * b + c) / fs;
                    }
                    let t_over = t_origin_ns as f64 * 1e-9 + sensor.position_m / v;
                    line += &format!(
                        " ch{c} at {:.2} m: {:+.2} ms ({:+.3} m), peak {:.2};",
                        sensor.position_m,
                        (t_peak - t_over) * 1e3,
                        (t_peak - t_over) * v,
                        peak
                    );
                    pts.push((sensor.position_m, t_peak));
                }
            }
            // Least-squares speed of x against the peak times.
            let n = pts.len() as f64;
            let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
            let mt = pts.iter().map(|p| p.1).sum::<f64>() / n;
            let sxt: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - mt)).sum();
            let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
            let v_line = sxx / sxt;
            let dsp: Vec<String> = dsp_axles(&site, &res, fs)
                .iter()
                .map(|a| {
                    format!(
                        "axle {}: {:.2} m/s ({:+.1} %), t0 {:+.2} ms, offset {:.3} m, residual {:.3} m",
                        a.axle_index,
                        a.speed_mps,
                        (a.speed_mps / v - 1.0) * 100.0,
                        (a.t_origin_ns - t_origin_ns) as f64 * 1e-6,
                        a.offset_m,
                        a.residual_m
                    )
                })
                .collect();
            eprintln!(
                "{name}, {v} m/s: peak-time line {v_line:.2} m/s ({:+.1} %)\n  peaks after the wheel is over the sensor:{line}\n  DSP: {dsp:?}",
                (v_line / v - 1.0) * 100.0
            );
            if name == "nominal" {
                assert!(
                    (v_line / v - 1.0).abs() < 0.01,
                    "nominal track: the signature should peak where the wheel is ({v_line} m/s for {v})"
                );
            }
        }
    }
}
