//! A small synthetic recording generator for tests and benches (not the twin): the quasi-static
//! rail acceleration of moving wheel loads on a beam on an elastic foundation, a broadband
//! rolling background that rises near each wheel, sensor noise, and short decaying impact bursts
//! at known times and positions. Deterministic for a seed.

use flatd_types::{ImpactTruth, PassageTruth, SampleBlock, Side, Site, WheelTruth, N_CHANNELS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::track::{pinned_pinned_hz, Foundation};

/// One synthetic train passage.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthTrain {
    /// Axle offsets from the leading axle, m.
    pub axle_offsets_m: Vec<f64>,
    /// Speed when the leading axle passes x = 0, m/s.
    pub speed_mps: f64,
    /// Constant acceleration along the track direction of travel, m/s^2 (negative: braking).
    pub accel_mps2: f64,
    /// Lowest speed: the train stops (holds speed 0) when it reaches it, m/s.
    pub stop_below_mps: f64,
    /// +1 or -1.
    pub direction: i8,
    /// Time at which the leading axle passes x = 0, s from the recording start.
    pub t_axle0_s: f64,
    /// Static wheel load, N (all wheels).
    pub static_load_n: f64,
    /// Flats: (axle, side, wheel circumference m, position of one impact m, peak accel m/s^2).
    pub flats: Vec<SynthFlat>,
}

impl SynthTrain {
    /// Two metro cars ([`two_car_offsets_m`], 16 wheels) at a constant `speed_mps` along site
    /// x, the leading axle at x = 0 at `t_axle0_s`, every wheel at 65 kN, with `flats`.
    pub fn two_car(speed_mps: f64, t_axle0_s: f64, flats: Vec<SynthFlat>) -> Self {
        Self {
            axle_offsets_m: two_car_offsets_m(),
            speed_mps,
            accel_mps2: 0.0,
            stop_below_mps: 0.0,
            direction: 1,
            t_axle0_s,
            static_load_n: 65e3,
            flats,
        }
    }
}

/// Two flats for [`SynthTrain::two_car`] at 20 m/s from 2 s (the DSP bench's train): axle 2
/// left, whose strike lands right over a left-rail sensor of the example site (its
/// quasi-static peak there is bridged), and axle 5 right.
pub fn two_flats() -> Vec<SynthFlat> {
    vec![
        SynthFlat {
            axle: 2,
            side: Side::Left,
            circumference_m: 2.89,
            phase_m: 2.5,
            peak_mps2: 80.0,
        },
        SynthFlat {
            axle: 5,
            side: Side::Right,
            circumference_m: 2.89,
            phase_m: 1.9,
            peak_mps2: 60.0,
        },
    ]
}

/// A flat on one wheel of a synthetic train.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthFlat {
    /// Axle index.
    pub axle: usize,
    /// Side.
    pub side: Side,
    /// Wheel circumference, m.
    pub circumference_m: f64,
    /// Track position of one of its impacts, m (others every circumference).
    pub phase_m: f64,
    /// Peak impact acceleration at zero distance, m/s^2.
    pub peak_mps2: f64,
}

/// Noise and background levels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthNoise {
    /// White sensor noise, m/s^2 RMS.
    pub sensor_rms_mps2: f64,
    /// Rolling background at the contact point at 20 m/s, m/s^2 RMS (scales with speed).
    pub rolling_rms_at_20mps: f64,
    /// Decay of the rolling background and of impacts along the rail, 1/m (amplitude).
    pub decay_per_m: f64,
}

impl Default for SynthNoise {
    fn default() -> Self {
        Self {
            sensor_rms_mps2: 0.02,
            rolling_rms_at_20mps: 1.5,
            decay_per_m: 0.6,
        }
    }
}

/// A synthetic recording: six channels and the truth of each train.
#[derive(Debug, Clone)]
pub struct SynthRecording {
    /// Time of the first sample, ns.
    pub t0_ns: i64,
    /// Sample rate, Hz.
    pub fs_hz: f64,
    /// Channels in site order, m/s^2.
    pub channels: [Vec<f32>; N_CHANNELS],
    /// Truth per train.
    pub truth: Vec<PassageTruth>,
}

impl SynthRecording {
    /// Cuts the recording into blocks of `n` samples, as acquisition would deliver them.
    pub fn blocks(&self, n: usize) -> Vec<SampleBlock> {
        let len = self.channels[0].len();
        let mut out = Vec::new();
        let mut i = 0;
        while i < len {
            let j = (i + n).min(len);
            let mut b = SampleBlock::empty(
                self.t0_ns + (i as f64 * 1e9 / self.fs_hz).round() as i64,
                self.fs_hz,
            );
            for c in 0..N_CHANNELS {
                b.channels[c] = self.channels[c][i..j].to_vec();
            }
            out.push(b);
            i = j;
        }
        out
    }
}

/// Position of an axle at offset `off` behind the leading one at time `t` (s), and its speed.
fn axle_state(tr: &SynthTrain, off_m: f64, t_s: f64) -> (f64, f64) {
    // Distance travelled by the train since the leading axle passed x = 0.
    let dt = t_s - tr.t_axle0_s;
    let v0 = tr.speed_mps;
    let a = tr.accel_mps2;
    let (s, v) = if a < 0.0 {
        let t_stop = (v0 - tr.stop_below_mps.max(0.0)) / (-a);
        if dt > t_stop {
            (v0 * t_stop + 0.5 * a * t_stop * t_stop, 0.0)
        } else {
            (v0 * dt + 0.5 * a * dt * dt, v0 + a * dt)
        }
    } else {
        (v0 * dt + 0.5 * a * dt * dt, v0 + a * dt)
    };
    let d = f64::from(tr.direction);
    (d * (s - off_m), v)
}

/// Generates `duration_s` of six channels at the site's rate with the given trains.
pub fn generate(
    site: &Site,
    trains: &[SynthTrain],
    noise: SynthNoise,
    duration_s: f64,
    seed: u64,
) -> SynthRecording {
    let fs = site.fs_hz;
    let n = (duration_s * fs).round() as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let found = Foundation::new(&site.track);
    let mut ch: [Vec<f32>; N_CHANNELS] = Default::default();
    let mut chf: Vec<Vec<f64>> = vec![vec![0.0; n]; N_CHANNELS];
    let f1 = pinned_pinned_hz(&site.track, site.track.sleeper.spacing_m, 1);
    // Bursts travel along the rail at the bending group velocity (the analysis assumes it).
    let c_g = crate::track::bending_group_velocity_mps(&site.track, f1);
    let f2 = pinned_pinned_hz(&site.track, site.track.sleeper.spacing_m, 2);
    let mut truth = Vec::new();
    // Rolling noise per channel: white noise band-limited to about 300 Hz - 3 kHz by one-pole
    // filters, the high-pass of second order (rail roughness excites little below a few
    // hundred hertz).
    let pole = (-2.0 * std::f64::consts::PI * 3000.0 / fs).exp();
    let pole_lo = (-2.0 * std::f64::consts::PI * 300.0 / fs).exp();
    for (ti, tr) in trains.iter().enumerate() {
        let d = f64::from(tr.direction);
        let mut wheels = Vec::new();
        for (a, off) in tr.axle_offsets_m.iter().enumerate() {
            for side in [Side::Left, Side::Right] {
                let mut impacts = Vec::new();
                for fl in tr.flats.iter().filter(|f| f.axle == a && f.side == side) {
                    for k in -6i32..=6 {
                        let x_imp = fl.phase_m + f64::from(k) * fl.circumference_m;
                        if !(-1.0..=site.zone_length_m() + 1.0).contains(&x_imp) {
                            continue;
                        }
                        // Time at which this axle reaches x_imp (bisection on the monotone path).
                        let (mut lo, mut hi) = (tr.t_axle0_s - 60.0, tr.t_axle0_s + 120.0);
                        let reached = |t: f64| d * axle_state(tr, *off, t).0 >= d * x_imp;
                        if !reached(hi) {
                            continue;
                        }
                        for _ in 0..80 {
                            let m = 0.5 * (lo + hi);
                            if reached(m) {
                                hi = m
                            } else {
                                lo = m
                            }
                        }
                        impacts.push(ImpactTruth {
                            t_ns: (hi * 1e9).round() as i64,
                            position_m: x_imp,
                            peak_contact_force_n: 0.0,
                        });
                    }
                }
                wheels.push(WheelTruth {
                    axle_index: a as u32,
                    side,
                    static_load_n: tr.static_load_n,
                    flat: None,
                    load_ratio: 1.0,
                    peak_contact_force_n: tr.static_load_n,
                    impacts,
                });
            }
        }
        truth.push(PassageTruth {
            train_index: ti as u32,
            direction: tr.direction,
            speed_mps: tr.speed_mps,
            t_axle0_at_origin_ns: (tr.t_axle0_s * 1e9).round() as i64,
            axle_offsets_m: tr.axle_offsets_m.clone(),
            wheels,
        });
    }
    for s in &site.sensors {
        let c = s.channel;
        let side = s.rail;
        let mut state = 0.0;
        let mut low = 0.0;
        let mut low2 = 0.0;
        for i in 0..n {
            let t = i as f64 / fs;
            let mut qs = 0.0;
            let mut roll_amp = 0.0;
            for tr in trains {
                for off in &tr.axle_offsets_m {
                    let (x, v) = axle_state(tr, *off, t);
                    let xi = x - s.position_m;
                    if xi.abs() < 8.0 {
                        qs += found.quasi_static_peak_mps2(tr.static_load_n, v) * found.shape(xi);
                        roll_amp += noise.rolling_rms_at_20mps
                            * (v / 20.0)
                            * (-noise.decay_per_m * xi.abs()).exp();
                    }
                }
            }
            let g: f64 = StandardNormal.sample(&mut rng);
            state = pole * state + (1.0 - pole) * g * 2.5;
            low = pole_lo * low + (1.0 - pole_lo) * state;
            let hp1 = state - low;
            low2 = pole_lo * low2 + (1.0 - pole_lo) * hp1;
            let w: f64 = StandardNormal.sample(&mut rng);
            chf[c][i] = qs + roll_amp * (hp1 - low2) * 1.5 + noise.sensor_rms_mps2 * w;
        }
        // Impacts: the rail's response to the few-ms force pulse (a damped 450 Hz mode, where the
        // twin's strikes carry most of their energy over the rolling noise), two damped modes at
        // the pinned–pinned frequencies, and a broadband click.
        for (tr, pt) in trains.iter().zip(&truth) {
            for fl in tr.flats.iter().filter(|f| f.side == side) {
                let wt = pt
                    .wheels
                    .iter()
                    .find(|w| w.axle_index as usize == fl.axle && w.side == side);
                let Some(wt) = wt else { continue };
                for imp in &wt.impacts {
                    let dist = (imp.position_m - s.position_m).abs();
                    let amp = fl.peak_mps2 * (-noise.decay_per_m * dist).exp();
                    let t0 = imp.t_ns as f64 * 1e-9 + dist / c_g;
                    let ph1: f64 = rng.random::<f64>() * std::f64::consts::TAU;
                    let i0 = (t0 * fs).ceil().max(0.0) as usize;
                    for i in i0..(i0 + (0.06 * fs) as usize).min(n) {
                        let tt = i as f64 / fs - t0;
                        let e = (-tt / 0.006).exp();
                        let click =
                            (-tt / 0.0008).exp() * (2.0 * std::f64::consts::PI * 4000.0 * tt).sin();
                        let thump =
                            (-tt / 0.003).exp() * (2.0 * std::f64::consts::PI * 450.0 * tt).sin();
                        chf[c][i] += amp
                            * (0.3 * thump
                                + 0.35 * e * (2.0 * std::f64::consts::PI * f1 * tt).sin()
                                + 0.2 * e * (2.0 * std::f64::consts::PI * f2 * tt + ph1).sin()
                                + 0.5 * click);
                    }
                }
            }
        }
        ch[c] = chf[c].iter().map(|x| *x as f32).collect();
    }
    SynthRecording {
        t0_ns: 0,
        fs_hz: fs,
        channels: ch,
        truth,
    }
}

/// A typical metro vehicle pair: two cars, two bogies each, 2.5 m axle base, 12 m bogie
/// centres, 6 m between neighbouring bogies of adjacent cars.
pub fn two_car_offsets_m() -> Vec<f64> {
    let car = |x0: f64| vec![x0, x0 + 2.5, x0 + 14.5, x0 + 17.0];
    let mut v = car(0.0);
    v.extend(car(23.0));
    v
}
