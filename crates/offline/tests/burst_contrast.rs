//! Diagnostic for issue 5 / 8: the contrast the DSP's burst detector sees at each true strike of
//! a flat (energy of the first difference in 1.25 ms blocks: the strike's block over the mean and
//! the median of the blocks 15-150 ms before and 40-150 ms after), on the diagnosis test site,
//! with the nominal viscous pads and with constant-loss pads (loss factor 0.15, the seed's case).
//! It prints, it does not check: run it with `cargo test --release -p flatd-offline --test
//! burst_contrast -- --ignored --nocapture` (about 20 s).
mod common;

use flatd_offline::diagnose::{generate, Effect, GenOptions};

#[test]
#[ignore = "diagnostic print, not a check"]
fn burst_stat_nominal_vs_pad() {
    let site = common::test_site();
    let gen = GenOptions {
        seed: 11,
        n_passages: 8,
        gap_s: 4.2,
        ..GenOptions::default()
    };
    for (name, eff) in [
        ("nominal", None),
        ("pad", Some(Effect::PadDamping { loss_factor: 0.15 })),
    ] {
        let m = generate(&site, eff.as_ref(), &gen).unwrap();
        let fs = m.fs_hz;
        let blk = 32usize;
        // block energies of the first difference per channel
        let e: Vec<Vec<f64>> = m
            .channels
            .iter()
            .map(|c| {
                c.chunks(blk)
                    .map(|b| {
                        b.windows(2)
                            .map(|w| ((w[1] - w[0]) as f64).powi(2))
                            .sum::<f64>()
                    })
                    .collect()
            })
            .collect();
        let fsd = fs / blk as f64;
        for p in m.truth.as_ref().unwrap() {
            for w in &p.wheels {
                if w.flat.is_none() {
                    continue;
                }
                for imp in &w.impacts {
                    if imp.position_m < 0.0 || imp.position_m > 3.6 {
                        continue;
                    }
                    let k = (((imp.t_ns - m.t0_ns) as f64 * 1e-9) * fsd) as isize;
                    let mut best = (0.0f64, 0.0f64, 0.0f64);
                    for s in site.sensors.iter().filter(|s| s.rail == w.side) {
                        let c = s.channel;
                        let ec = &e[c];
                        let at = |i: isize| ec.get(i.max(0) as usize).copied().unwrap_or(0.0);
                        let burst = (k - 1..=k + 2).map(at).fold(0.0, f64::max);
                        let (wn, wa, wb) = (
                            (0.015 * fsd) as isize,
                            (0.04 * fsd) as isize,
                            (0.15 * fsd) as isize,
                        );
                        let mut v: Vec<f64> =
                            (k - wb..k - wn).chain(k + wa..k + wb).map(at).collect();
                        let mean = v.iter().sum::<f64>() / v.len() as f64;
                        v.sort_by(f64::total_cmp);
                        let med = v[v.len() / 2];
                        if burst / mean > best.0 {
                            best = (burst / mean, burst / med, mean);
                        }
                    }
                    eprintln!("{name} passage {} axle {} {:?} {:?} x {:.2} F {:.0} kN ratio {:.2}: burst/mean {:.1} burst/median {:.1} bg {:.3e}",
                        p.train_index, w.axle_index, w.side, w.flat.as_ref().map(|f| format!("{:?}", f.shape)), imp.position_m, imp.peak_contact_force_n/1e3, w.load_ratio, best.0, best.1, best.2);
                }
            }
        }
    }
}
