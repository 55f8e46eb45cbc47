//! Diagnostic for issue 5 / 8: which band of the rail acceleration gives flat strikes the best
//! contrast over rolling noise, with the nominal viscous pads and with constant-loss pads (loss
//! factor 0.15). For each envelope (first difference as the DSP uses, the signal itself, and
//! causal band-passes) it prints, per twin, the strike contrast (energy in the strike's 1.25 ms
//! blocks over the mean of the blocks 15-150 ms before and 40-150 ms after, strongest sensor of
//! the rail) at the true strikes inside the zone, and the same statistic's 99.9th percentile
//! away from any strike (the false-alarm level). It prints, it does not check:
//! `cargo test --release -p flatd-offline --test burst_bands -- --ignored --nocapture`.
mod common;

use flatd_dsp::filter::{Band, Sos};
use flatd_offline::diagnose::{generate, Effect, GenOptions};

fn quant(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q) as usize]
}

#[test]
#[ignore = "diagnostic print, not a check"]
fn burst_contrast_per_band() {
    let site = common::test_site();
    let gen = common::gen_world(GenOptions {
        seed: 11,
        n_passages: 8,
        gap_s: 4.2,
        ..GenOptions::default()
    });
    let bands: Vec<(&str, Option<Band>, bool, usize)> = vec![
        ("diff", None, true, 4),
        ("raw", None, false, 4),
        ("bp 50-300", Some(Band::BandPass(50.0, 300.0)), false, 4),
        ("bp 300-800", Some(Band::BandPass(300.0, 800.0)), false, 4),
        ("bp 800-1600", Some(Band::BandPass(800.0, 1600.0)), false, 4),
        (
            "bp 1600-3200",
            Some(Band::BandPass(1600.0, 3200.0)),
            false,
            4,
        ),
        (
            "bp 3200-6400",
            Some(Band::BandPass(3200.0, 6400.0)),
            false,
            4,
        ),
        ("hp 1600", Some(Band::HighPass(1600.0)), false, 4),
        ("lp 800", Some(Band::LowPass(800.0)), false, 4),
        ("bp2 300-800", Some(Band::BandPass(300.0, 800.0)), false, 2),
        (
            "bp2 250-1000",
            Some(Band::BandPass(250.0, 1000.0)),
            false,
            2,
        ),
        ("bp2 400-900", Some(Band::BandPass(400.0, 900.0)), false, 2),
        ("bp2 200-700", Some(Band::BandPass(200.0, 700.0)), false, 2),
    ];
    for (name, eff) in [
        ("nominal", None),
        ("pad", Some(Effect::PadDamping { loss_factor: 0.15 })),
    ] {
        let m = generate(&site, eff.as_ref(), &gen).unwrap();
        let fs = m.fs_hz;
        let blk = 32usize;
        let fsd = fs / blk as f64;
        let (wn, wa, wb) = (
            (0.015 * fsd) as isize,
            (0.04 * fsd) as isize,
            (0.15 * fsd) as isize,
        );
        // strikes (block index, rail) inside the zone, and all strike blocks
        let mut strikes = Vec::new();
        let mut all = Vec::new();
        for p in m.truth.as_ref().unwrap() {
            for w in &p.wheels {
                for imp in &w.impacts {
                    let k = (((imp.t_ns - m.t0_ns) as f64 * 1e-9) * fsd) as isize;
                    all.push(k);
                    if w.flat.is_some() && imp.position_m >= 0.0 && imp.position_m <= 3.6 {
                        strikes.push((k, w.side, w.load_ratio));
                    }
                }
            }
        }
        for (bname, band, diff, order) in &bands {
            let e: Vec<Vec<f64>> = m
                .channels
                .iter()
                .map(|c| {
                    let mut x: Vec<f64> = c.iter().map(|v| f64::from(*v)).collect();
                    if *diff {
                        let mut prev = x[0];
                        for v in x.iter_mut() {
                            let d = *v - prev;
                            prev = *v;
                            *v = d;
                        }
                    }
                    if let Some(b) = band {
                        Sos::butterworth(*order, *b, fs)
                            .unwrap()
                            .filter_inplace(&mut x);
                    }
                    x.chunks(blk)
                        .map(|b| b.iter().map(|v| v * v).sum())
                        .collect()
                })
                .collect();
            let nb = e[0].len() as isize;
            let stat = |c: usize, k: isize| -> f64 {
                let ec = &e[c];
                let at = |i: isize| ec.get(i.clamp(0, nb - 1) as usize).copied().unwrap_or(0.0);
                let burst = at(k - 1) + at(k) + at(k + 1);
                let mut s = 0.0;
                let mut n = 0.0;
                for j in (k - wb..k - wn).chain(k + wa..k + wb) {
                    s += at(j);
                    n += 1.0;
                }
                burst / (3.0 * s / n).max(1e-30)
            };
            let mut con = Vec::new();
            for &(k, side, _) in &strikes {
                let mut best = 0.0f64;
                for s in site.sensors.iter().filter(|s| s.rail == side) {
                    for kk in k - 1..=k + 2 {
                        best = best.max(stat(s.channel, kk));
                    }
                }
                con.push(best);
            }
            // false-alarm level: blocks > 0.2 s from any strike
            let mut quiet = Vec::new();
            for k in (wb..nb - wb).step_by(1) {
                if all.iter().any(|a| (a - k).abs() < (0.2 * fsd) as isize) {
                    continue;
                }
                for c in 0..6 {
                    quiet.push(stat(c, k));
                }
            }
            let n = con.len();
            let mut c2 = con.clone();
            let fa = quant(&mut quiet, 0.999);
            let fmax = quant(&mut quiet, 1.0);
            let det = con.iter().filter(|c| **c > 1.5 * fmax.max(6.0)).count();
            eprintln!(
                "{name:8} {bname:13} strikes {n}: contrast min {:.1} p10 {:.1} median {:.1}; quiet p99.9 {:.1} max {:.1}; above 1.5 x max(quiet max, 6): {det}/{n}",
                quant(&mut c2.clone(), 0.0),
                quant(&mut c2.clone(), 0.1),
                quant(&mut c2, 0.5),
                fa,
                fmax
            );
        }
    }
}
