//! Passages of a recording: the analysis window of each passage, the wheel runs that
//! re-simulate it with a given twin (same speed, loads, flats and timing as the truth; the
//! diagnosis' own roughness draw), and parallel execution of the runs on the sample grid.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use flatd_twin::{RoughnessSpec, TwinError, TwinModel, WheelResult, WheelRun};
use flatd_types::{PassageTruth, Side, Site, N_CHANNELS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Analysis window of one passage: sample range of the recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// First sample (index into the recording).
    pub start: usize,
    /// Number of samples.
    pub len: usize,
}

/// The window from one bay before the first axle enters the zone to one bay after the last
/// leaves it; None when it does not lie inside a recording of `n` samples.
pub fn window(site: &Site, p: &PassageTruth, t0_ns: i64, fs_hz: f64, n: usize) -> Option<Window> {
    let v = p.speed_mps;
    if !(v.is_finite() && v > 0.0) {
        return None;
    }
    let zone = site.zone_length_m();
    let bay = site.bays_m.first().copied().unwrap_or(0.6);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &off in &p.axle_offsets_m {
        let t_origin = (p.t_axle0_at_origin_ns - t0_ns) as f64 * 1e-9 + off / v;
        let t_end = t_origin + p.direction as f64 * zone / v;
        lo = lo.min(t_origin.min(t_end));
        hi = hi.max(t_origin.max(t_end));
    }
    let lo = ((lo - bay / v) * fs_hz).floor();
    let hi = ((hi + bay / v) * fs_hz).ceil();
    if !(lo >= 0.0 && hi <= n as f64 && hi > lo) {
        return None;
    }
    Some(Window {
        start: lo as usize,
        len: (hi - lo) as usize,
    })
}

/// The wheel runs of one passage on a grid starting at `grid_t0_ns`; each wheel's roughness
/// drawn from `seed`, its shortest wavelength `min_wavelength_m` (the diagnosis uses
/// [`ROUGHNESS_MIN_WAVELENGTH_M`]), its contact filter per component when
/// `filter_per_component` (the diagnosis' default).
pub fn wheel_runs(
    site: &Site,
    p: &PassageTruth,
    grid_t0_ns: i64,
    seed: u64,
    min_wavelength_m: f64,
    filter_per_component: bool,
) -> Vec<WheelRun> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    p.wheels
        .iter()
        .filter_map(|w| {
            let off = *p.axle_offsets_m.get(w.axle_index as usize)?;
            Some(WheelRun {
                side: w.side,
                direction: p.direction,
                speed_mps: p.speed_mps,
                static_load_n: w.static_load_n,
                unsprung_mass_kg: site.vehicle.unsprung_mass_kg,
                wheel_radius_m: site.vehicle.wheel_radius_m,
                hertz_constant_n_per_m1p5: site.vehicle.hertz_constant_n_per_m1p5,
                flat: w.flat,
                t_at_origin_ns: p.t_axle0_at_origin_ns + (off / p.speed_mps * 1e9).round() as i64,
                grid_t0_ns,
                roughness: Some(RoughnessSpec {
                    seed: rng.random(),
                    min_wavelength_m,
                    contact_filter_per_component: filter_per_component,
                    ..RoughnessSpec::default()
                }),
            })
        })
        .collect()
}

/// Shortest roughness wavelength of the diagnosis' simulations (generator and re-simulations),
/// m: the end of the ISO 3095 table. The twin's own default, 0.01 m, leaves a wheel's rail
/// nothing to excite above speed / 1 cm (1.5-3 kHz on the test site), so that a sensor-side
/// filter at 3-4 kHz is seen only through the flats' strikes; the contact filter attenuates
/// the shorter wavelengths (see `docs/discrepancy.md`, session 19).
pub const ROUGHNESS_MIN_WAVELENGTH_M: f64 = 0.00315;

/// Serde default of `run_fade_m` in the options: [`RUN_FADE_M`].
pub fn default_run_fade_m() -> f64 {
    RUN_FADE_M
}

/// Serde default of the options' switches that default to on.
pub fn default_true() -> bool {
    true
}

/// Serde default of `roughness_min_wavelength_m` in the options:
/// [`ROUGHNESS_MIN_WAVELENGTH_M`].
pub fn default_roughness_min_wavelength_m() -> f64 {
    ROUGHNESS_MIN_WAVELENGTH_M
}

/// Runs wheels on `threads` threads, each taking [`TwinModel::lane_groups`] of wheels side by
/// side (results in the order of `runs`, each `run_wheel`'s bit for bit).
pub fn run_all(
    model: &TwinModel,
    runs: &[WheelRun],
    threads: usize,
) -> Result<Vec<WheelResult>, TwinError> {
    let slots: Vec<Mutex<Option<Result<WheelResult, TwinError>>>> =
        runs.iter().map(|_| Mutex::new(None)).collect();
    let groups = TwinModel::lane_groups(runs, threads);
    let next = AtomicUsize::new(0);
    let work = || loop {
        let g = next.fetch_add(1, Ordering::SeqCst);
        let Some(group) = groups.get(g) else {
            break;
        };
        let refs: Vec<&WheelRun> = group.iter().map(|&i| &runs[i]).collect();
        for (&i, r) in group.iter().zip(model.run_wheels(&refs)) {
            if let Ok(mut s) = slots[i].lock() {
                *s = Some(r);
            }
        }
    };
    std::thread::scope(|sc| {
        for _ in 1..threads.clamp(1, 16) {
            sc.spawn(work);
        }
        work();
    });
    let mut out = Vec::with_capacity(runs.len());
    for (i, s) in slots.into_iter().enumerate() {
        let r = s
            .into_inner()
            .map_err(|_| TwinError::Numerical("worker thread panicked".into()))?
            .ok_or_else(|| TwinError::Numerical(format!("wheel run {i} not done")))?;
        out.push(r?);
    }
    Ok(out)
}

/// A length of travel over which to fade each wheel run's sensor signals in at its start and
/// out at its end in [`superpose`], m: one nominal bay (the runs start and end two bays outside
/// the zone, see [`super::fast_twin_options`]). The default of `GenOptions::run_fade_m` and
/// `DiagnoseOptions::run_fade_m` since 2026-12-23 (see `docs/discrepancy.md`).
pub const RUN_FADE_M: f64 = 0.6;

/// Adds wheel results into six channels covering grid samples `start .. start + len`.
///
/// With `fade_m > 0`, each run's signals fade in over its first and out over its last `fade_m`
/// of travel (raised cosine); with 0 they are cut off, as before 2026-12-22. A run starts with
/// the track at rest under the wheel's static load and ends where the simulation stops, so its
/// sensor signals jump there: at the sensor a wheel 2-3 m away still carries about a tenth of
/// its quasi-static peak plus its roughness ringing (10-20 m/s^2 RMS 2 m away at 25 m/s). Cut
/// off abruptly, the jump passes the quasi-static low-pass of the comparison
/// ([`super::features::qs_shape`]) as a random transient. With the 2.2 m wheelbase of the
/// generated bogies, the leading axle's run ends 0.5 m of travel after the trailing axle passes
/// the last sensor of the test site, so every sensor-3 shape carried such a transient: it held
/// the largest disagreements of the null cases (channels 2 and 5, z up to 4 on 4 held-out
/// passages). A fade spreads the cut over a bay.
pub fn superpose(
    results: &[WheelResult],
    start: usize,
    len: usize,
    fade_m: f64,
) -> [Vec<f32>; N_CHANNELS] {
    let mut ch: [Vec<f32>; N_CHANNELS] = Default::default();
    for c in ch.iter_mut() {
        *c = vec![0.0; len];
    }
    for r in results {
        let n_fade = if fade_m > 0.0 && r.speed_mps.is_finite() && r.speed_mps > 0.0 {
            (fade_m / r.speed_mps * r.fs_hz).round() as usize
        } else {
            0
        };
        for (sig, &c) in r.accel_mps2.iter().zip(&r.sensor_channels) {
            if c >= N_CHANNELS {
                continue;
            }
            let n = sig.len();
            let nf = n_fade.min(n / 2);
            for (k, &a) in sig.iter().enumerate() {
                let g = r.first_sample + k as i64 - start as i64;
                if g >= 0 && (g as usize) < len {
                    let e = k.min(n - 1 - k);
                    let w = if e < nf {
                        0.5 - 0.5 * (std::f64::consts::PI * (e as f64 + 0.5) / nf as f64).cos()
                    } else {
                        1.0
                    };
                    ch[c][g as usize] += (f64::from(a) * w) as f32;
                }
            }
        }
    }
    ch
}

/// Adds white Gaussian noise of `rms` (Box–Muller on a seeded ChaCha stream).
pub fn add_noise(x: &mut [f32], rms: f64, rng: &mut ChaCha8Rng) {
    if rms <= 0.0 {
        return;
    }
    for v in x.iter_mut() {
        let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = rng.random();
        let n = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
        *v += (rms * n) as f32;
    }
}

/// The side a channel's sensor is on, if the site has it.
pub fn channel_side(site: &Site, ch: usize) -> Option<Side> {
    site.sensors
        .iter()
        .find(|s| s.channel == ch)
        .map(|s| s.rail)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(first: i64, n: usize, speed: f64) -> WheelResult {
        WheelResult {
            t0_ns: 0,
            first_sample: first,
            fs_hz: 25_600.0,
            contact_force_n: Vec::new(),
            accel_mps2: vec![vec![2.0; n]],
            sensor_channels: vec![1],
            impacts: Vec::new(),
            peak_contact_force_n: 0.0,
            load_ratio: 1.0,
            static_load_n: 65_000.0,
            mean_contact_force_n: 65_000.0,
            loss_of_contact: false,
            speed_mps: speed,
            direction: 1,
            t_at_origin_ns: 0,
        }
    }

    /// Without a fade the runs add as they are; with one, a run's signal rises as a raised
    /// cosine over `fade_m / speed` at each end (0.6 m at 20 m/s: 768 samples), is untouched in
    /// between, and the fade is symmetric.
    #[test]
    fn superpose_fades_each_run_at_its_ends() {
        let r = [result(10, 4000, 20.0)];
        let cut = superpose(&r, 0, 4100, 0.0);
        assert!(cut[1][10..4010].iter().all(|&v| v == 2.0));
        assert!(cut[1][..10]
            .iter()
            .chain(&cut[1][4010..])
            .all(|&v| v == 0.0));
        assert!(cut[0].iter().all(|&v| v == 0.0));
        let faded = superpose(&r, 0, 4100, 0.6);
        let y = &faded[1][10..4010];
        assert!(y[0] > 0.0 && y[0] < 1e-4, "{}", y[0]);
        assert!((y[383] - 1.0).abs() < 0.01, "half way: {}", y[383]);
        assert!(y[767] < 2.0 && y[767] > 1.999);
        assert!(y[768..4000 - 768].iter().all(|&v| v == 2.0));
        for k in 0..768 {
            assert_eq!(y[k], y[3999 - k]);
        }
        assert!(y.windows(2).take(767).all(|w| w[1] > w[0]));
    }
}
