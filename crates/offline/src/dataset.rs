//! Labelled training data from the twin through the operational DSP: draws flat shape, length,
//! depth, speed, load, impact position, roughness and sensor noise; simulates a two-axle bogie
//! with `flatd_twin::TwinModel::run_wheel`; runs the six-channel signal through the same
//! `flatd_dsp::Analyzer` as operation; labels each wheel with the peak contact force of the
//! impact the DSP detected (matched by time to the twin's `ImpactTruth`) over the static load.
//! Format in `docs/dataset.md`.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use flatd_dsp::{Analyzer, CorrectionTable, PassageAnalysis};
use flatd_model::{Dataset, DatasetHeader, DatasetRow, DATASET_SCHEMA_VERSION};
use flatd_twin::{RoughnessSpec, TwinModel, TwinOptions, WheelResult, WheelRun};
use flatd_types::{FlatShape, FlatSpec, SampleBlock, Side, Site, N_CHANNELS, TWIN_VERSION};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What to draw. Ranges are intersected with the site's where the site has one.
#[derive(Debug, Clone)]
pub struct DatasetOptions {
    /// Rows wanted.
    pub n: usize,
    /// Master seed: item `i` draws from stream `i` of ChaCha8 seeded with it, so the rows do
    /// not depend on the thread count.
    pub seed: u64,
    /// Probability that a wheel of the bogie's flat axle is healthy (the other axle always
    /// is).
    pub healthy_fraction: f64,
    /// Speed range, m/s (issue: 20-120 km/h); intersected with the site's speed range.
    pub speed_range_mps: [f64; 2],
    /// Flat length range, m.
    pub length_range_m: [f64; 2],
    /// How flat lengths are drawn over `length_range_m`.
    pub length_dist: LengthDist,
    /// Depth of rounded flats as a share of the chord depth of the same length.
    pub rounded_depth_share: [f64; 2],
    /// Roughness level offset range, dB (a draw per wheel on the twin's default spectrum).
    pub roughness_offset_db: [f64; 2],
    /// White sensor noise range, RMS m/s^2 (a draw per bogie).
    pub noise_rms_mps2: [f64; 2],
    /// Axle spacing of the simulated bogie, m.
    pub bogie_wheelbase_m: f64,
    /// Worker threads (2 on this machine).
    pub threads: usize,
    /// Twin numerical options.
    pub twin: TwinOptions,
    /// Command line recorded in the header.
    pub command_line: String,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        Self {
            n: 1000,
            seed: 1,
            healthy_fraction: 0.15,
            speed_range_mps: [20.0 / 3.6, 120.0 / 3.6],
            length_range_m: [0.010, 0.100],
            length_dist: LengthDist::Uniform,
            rounded_depth_share: [0.2, 1.0],
            roughness_offset_db: [-6.0, 6.0],
            noise_rms_mps2: [0.2, 2.0],
            bogie_wheelbase_m: 2.5,
            threads: 2,
            twin: TwinOptions {
                threads: 1,
                ..TwinOptions::default()
            },
            command_line: String::new(),
        }
    }
}

/// Errors of data-set generation.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The twin could not be built or a run failed.
    #[error("twin: {0}")]
    Twin(#[from] flatd_twin::TwinError),
    /// The DSP could not be planned for the site.
    #[error("dsp: {0}")]
    Dsp(#[from] flatd_dsp::DspError),
    /// An option is out of range.
    #[error("dataset option `{name}`: {reason}")]
    Option {
        /// Option.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Too many draws gave no usable row.
    #[error("only {rows} usable rows after {items} bogies ({skipped} wheels skipped: {why})")]
    TooFewRows {
        /// Rows obtained.
        rows: usize,
        /// Bogies simulated.
        items: usize,
        /// Wheels skipped.
        skipped: usize,
        /// Counts by reason.
        why: String,
    },
}

/// Why a simulated wheel gave no row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Skip {
    /// The DSP did not find the two axles.
    AxlesNotFound,
    /// A flat wheel without a detected impact.
    ImpactNotDetected,
    /// The detected impact matched no true impact within 5 ms.
    ImpactUnmatched,
    /// Features or corrected features withheld.
    NoFeatures,
}

/// One drawn wheel.
#[derive(Debug, Clone)]
struct Draw {
    side: Side,
    axle: usize,
    flat: Option<FlatSpec>,
    static_load_n: f64,
    roughness: RoughnessSpec,
}

fn fnv1a(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("fnv1a64:{h:016x}")
}

/// Hash of a validated site (FNV-1a of its JSON form). The binary may overwrite
/// `DatasetHeader::site_hash` with a hash of the site file.
pub fn site_hash(site: &Site) -> String {
    fnv1a(serde_json::to_string(site).unwrap_or_default().as_bytes())
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller (no rand_distr dependency in this crate).
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// How flat lengths are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LengthDist {
    /// Uniform over the range: as many 90-100 mm flats as 10-20 mm ones.
    #[default]
    Uniform,
    /// Uniform in ln(length): each factor of length equally likely (over 10-100 mm half the
    /// flats are under 32 mm), so small flats and small load ratios are sampled as densely as
    /// large ones.
    LogUniform,
    /// Each flat's length uniform or log-uniform with equal odds (a second random number per
    /// flat): the density of a uniform and a log-uniform set merged.
    Mixed,
}

impl LengthDist {
    /// Draws a length over `r` (uniform and log-uniform take one random number, so the other
    /// draws of a bogie are the same under either; mixed takes two).
    fn draw(self, rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
        match self {
            LengthDist::Uniform => uniform(rng, r),
            LengthDist::LogUniform => uniform(rng, [r[0].ln(), r[1].ln()]).exp(),
            LengthDist::Mixed => {
                let d = if rng.random::<bool>() {
                    LengthDist::LogUniform
                } else {
                    LengthDist::Uniform
                };
                d.draw(rng, r)
            }
        }
    }
}

fn uniform(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

/// Result of one bogie: rows (in wheel order) and skips.
type ItemOut = Result<(Vec<DatasetRow>, Vec<Skip>), DatasetError>;

struct Ctx<'a> {
    site: &'a Site,
    twin: &'a TwinModel,
    analyzer: &'a Analyzer,
    opts: &'a DatasetOptions,
    speed: [f64; 2],
    has_corrections: bool,
}

/// One simulated bogie: its draws, the twin's results and the six recorded channels.
struct Bogie {
    v: f64,
    /// Time of the leading axle's start of run (diagnostic prints).
    #[cfg_attr(not(test), allow(dead_code))]
    lead_s: f64,
    results: Vec<(Draw, WheelResult)>,
    channels: [Vec<f32>; N_CHANNELS],
}

#[cfg(test)]
impl<'a> Ctx<'a> {
    /// The generator's context without a correction table, over the options' speeds (the
    /// diagnostic and yield tests).
    fn uncorrected(
        site: &'a Site,
        twin: &'a TwinModel,
        analyzer: &'a Analyzer,
        opts: &'a DatasetOptions,
    ) -> Self {
        Self {
            site,
            twin,
            analyzer,
            opts,
            speed: speed_window(site, opts),
            has_corrections: false,
        }
    }
}

fn simulate_item(ctx: &Ctx<'_>, item: u64) -> ItemOut {
    let bogie = simulate_bogie(ctx, item)?;
    let (records, _last) = run_analyzer(ctx.analyzer, &bogie.channels, ctx.site.fs_hz);
    #[cfg(test)]
    if DEBUG.with(|d| d.get()) {
        debug_print(ctx.opts, &bogie, &records, _last.as_ref());
    }
    label_bogie(ctx, item, &bogie, records)
}

/// The operational DSP, fresh for every bogie (so rows do not depend on scheduling), on the
/// recorded channels in 10 ms blocks.
fn run_analyzer(
    analyzer: &Analyzer,
    channels: &[Vec<f32>; N_CHANNELS],
    fs: f64,
) -> (Vec<flatd_types::WheelRecord>, Option<PassageAnalysis>) {
    let mut analyzer = analyzer.clone();
    let n_rec = channels[0].len();
    let block_len = (fs * 0.01).round().max(1.0) as usize;
    let mut records = Vec::new();
    let mut k = 0;
    while k < n_rec {
        let e = (k + block_len).min(n_rec);
        let block = SampleBlock {
            t0_ns: (k as f64 * 1e9 / fs).round() as i64,
            fs_hz: fs,
            channels: std::array::from_fn(|c| channels[c][k..e].to_vec()),
            events: Vec::new(),
        };
        records.extend(analyzer.push(&block));
        k = e;
    }
    records.extend(analyzer.finish());
    (records, analyzer.last_passage().cloned())
}

fn simulate_bogie(ctx: &Ctx<'_>, item: u64) -> Result<Bogie, DatasetError> {
    let (site, opts) = (ctx.site, ctx.opts);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    rng.set_stream(item);
    let radius = site.vehicle.wheel_radius_m;
    let v = uniform(&mut rng, ctx.speed);
    let noise_rms = uniform(&mut rng, opts.noise_rms_mps2);
    let mut draws = Vec::with_capacity(4);
    // Flats come from a locked, sliding axle: one axle of the bogie carries them (each of its
    // wheels flat with probability 1 - healthy_fraction), the other axle rolls healthy. (A
    // bogie with three or four heavy flats buries the quasi-static axle signatures under impact
    // ring-down at low speed; see docs/dataset.md.)
    let flat_axle = rng.random_range(0..2usize);
    for axle in 0..2 {
        for side in [Side::Left, Side::Right] {
            let flat = if axle != flat_axle || rng.random::<f64>() < opts.healthy_fraction {
                None
            } else {
                let length_m = opts.length_dist.draw(&mut rng, opts.length_range_m);
                let chord = FlatSpec::chord_depth_m(length_m, radius);
                let (shape, depth_m) = match rng.random_range(0..3u32) {
                    0 => (FlatShape::New, None),
                    1 => {
                        let wear = rng.random_range(0.1..0.9);
                        // Wear rounds the edges and removes depth: between the chord and the
                        // rounded-flat share, in proportion to wear.
                        let share =
                            1.0 - wear * (1.0 - uniform(&mut rng, opts.rounded_depth_share));
                        (FlatShape::Intermediate { wear }, Some(chord * share))
                    }
                    _ => (
                        FlatShape::Rounded,
                        Some(chord * uniform(&mut rng, opts.rounded_depth_share)),
                    ),
                };
                // Uniform over one revolution: the first strike lands anywhere within one
                // circumference of the zone entry, so impact positions cover every phase.
                let angle_rad = rng.random_range(0.0..std::f64::consts::TAU);
                Some(FlatSpec {
                    shape,
                    length_m,
                    depth_m,
                    angle_rad,
                })
            };
            let static_load_n = uniform(&mut rng, site.vehicle.static_load_range_n);
            let roughness = RoughnessSpec {
                offset_db: uniform(&mut rng, opts.roughness_offset_db),
                seed: rng.next_u64(),
                ..RoughnessSpec::default()
            };
            draws.push(Draw {
                side,
                axle,
                flat,
                static_load_n,
                roughness,
            });
        }
    }
    let noise_seed = rng.next_u64();

    // Time base: 1.5 s of noise before the earliest wheel signal (noise floor for the DSP),
    // 0.5 s after the last.
    let fs = site.fs_hz;
    let (s0, _) = ctx.twin.run_extent_m();
    let lead_s = 1.5 + (-s0).max(0.0) / v;
    let runs: Vec<WheelRun> = draws
        .iter()
        .map(|d| {
            let t_origin_s = lead_s + d.axle as f64 * opts.bogie_wheelbase_m / v;
            WheelRun {
                static_load_n: d.static_load_n,
                flat: d.flat,
                t_at_origin_ns: (t_origin_s * 1e9).round() as i64,
                grid_t0_ns: 0,
                roughness: Some(d.roughness.clone()),
                ..ctx.twin.default_run(d.side, v)
            }
        })
        .collect();
    // The bogie's four wheels side by side (the same results as one by one).
    let refs: Vec<&WheelRun> = runs.iter().collect();
    let mut results: Vec<(Draw, WheelResult)> = Vec::with_capacity(4);
    for (d, r) in draws.into_iter().zip(ctx.twin.run_wheels(&refs)) {
        results.push((d, r?));
    }
    let k_end = results
        .iter()
        .map(|(_, r)| r.first_sample + r.contact_force_n.len() as i64)
        .max()
        .unwrap_or(0);
    let n_rec = (k_end.max(0) as usize) + (0.5 * fs) as usize;
    let mut channels: [Vec<f32>; N_CHANNELS] = Default::default();
    for c in channels.iter_mut() {
        *c = vec![0.0; n_rec];
    }
    for (_, r) in &results {
        for (sig, &ch) in r.accel_mps2.iter().zip(&r.sensor_channels) {
            let off = r.first_sample.max(0) as usize;
            for (k, &a) in sig.iter().enumerate() {
                if let Some(x) = channels[ch].get_mut(off + k) {
                    *x += a;
                }
            }
        }
    }
    let mut nrng = ChaCha8Rng::seed_from_u64(noise_seed);
    for (ch, sig) in channels.iter_mut().enumerate() {
        let range = site
            .sensors
            .iter()
            .find(|s| s.channel == ch)
            .map_or(f64::INFINITY, |s| s.range_mps2);
        for x in sig.iter_mut() {
            *x = ((*x as f64) + noise_rms * normal(&mut nrng)).clamp(-range, range) as f32;
        }
    }

    Ok(Bogie {
        v,
        lead_s,
        results,
        channels,
    })
}

/// Diagnostic print of the DSP's view of one bogie (the `print_one_item` test).
#[cfg(test)]
fn debug_print(
    opts: &DatasetOptions,
    bogie: &Bogie,
    records: &[flatd_types::WheelRecord],
    last: Option<&PassageAnalysis>,
) {
    let Bogie {
        v,
        lead_s,
        results,
        channels,
    } = bogie;
    let (v, lead_s) = (*v, *lead_s);
    let n_rec = channels[0].len();
    eprintln!("n_rec {n_rec} lead_s {lead_s} v {v}");
    if let Ok(path) = std::env::var("FLATD_DEBUG_DUMP") {
        // Raw little-endian f32, channel after channel, for offline plotting.
        let mut bytes = Vec::with_capacity(n_rec * 24);
        for c in channels.iter() {
            for x in c {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        }
        let _ = std::fs::write(&path, bytes);
        let truth: Vec<String> = results
            .iter()
            .map(|(d, r)| {
                format!(
                    "{} {:?} {} {:?}",
                    d.axle,
                    d.side,
                    lead_s + d.axle as f64 * opts.bogie_wheelbase_m / v,
                    r.impacts
                        .iter()
                        .map(|i| (i.t_ns, i.position_m))
                        .collect::<Vec<_>>()
                )
            })
            .collect();
        let _ = std::fs::write(format!("{path}.txt"), truth.join("\n"));
    }
    for (d, r) in results.iter() {
        eprintln!(
            "draw axle {} {:?} first_sample {} len {} ratio {} impacts {}",
            d.axle,
            d.side,
            r.first_sample,
            r.contact_force_n.len(),
            r.load_ratio,
            r.impacts.len()
        );
    }
    for r in records {
        eprintln!("{}", serde_json::to_string(r).unwrap_or_default());
    }
    if let Some(pa) = last {
        eprintln!(
            "last passage: {} records, notes {:?}, axles {}",
            pa.records.len(),
            pa.notes,
            pa.axles.len()
        );
        for (d, r) in results.iter() {
            for i in &r.impacts {
                eprintln!(
                    "truth axle {} {:?}: strike t {:.4} s at x {:.3} m, ratio {:.3}",
                    d.axle,
                    d.side,
                    i.t_ns as f64 * 1e-9,
                    i.position_m,
                    i.peak_contact_force_n / d.static_load_n
                );
            }
        }
        for i in &pa.impacts {
            eprintln!(
                "dsp {:?} axle {:?}: t {:.4} s at x {:.3} m, burst ratio {:.1}",
                i.side,
                i.axle_index,
                i.t_ns as f64 * 1e-9,
                i.position_m,
                i.energy_ratio
            );
        }
    }
}

/// The twin's strike that the DSP's impact at `t_imp_ns` saw: the nearest within 5 ms. Strikes
/// of one wheel are a circumference apart (>= 85 ms at 120 km/h): 5 ms separates the matched
/// strike from its neighbours with a wide margin.
fn matched_strike(r: &WheelResult, t_imp_ns: i64) -> Option<&flatd_types::ImpactTruth> {
    r.impacts
        .iter()
        .filter(|i| (i.t_ns - t_imp_ns).abs() <= 5_000_000)
        .min_by_key(|i| (i.t_ns - t_imp_ns).abs())
}

/// Rows of one simulated bogie from the DSP's records.
fn label_bogie(
    ctx: &Ctx<'_>,
    item: u64,
    bogie: &Bogie,
    records: Vec<flatd_types::WheelRecord>,
) -> ItemOut {
    let site = ctx.site;
    let radius = site.vehicle.wheel_radius_m;
    let (v, results) = (bogie.v, &bogie.results);
    let mut rows = Vec::new();
    let mut skips = Vec::new();
    let n_axles = records.iter().map(|r| r.axle_index + 1).max().unwrap_or(0);
    if n_axles != 2 || records.len() != 4 {
        skips.extend(std::iter::repeat_n(Skip::AxlesNotFound, 4));
        return Ok((rows, skips));
    }
    for (wi, (d, r)) in results.iter().enumerate() {
        let Some(rec) = records
            .iter()
            .find(|x| x.axle_index as usize == d.axle && x.side == d.side)
        else {
            skips.push(Skip::AxlesNotFound);
            continue;
        };
        let Some(features) = rec.features else {
            skips.push(Skip::NoFeatures);
            continue;
        };
        let corrected = match (rec.corrected_features, ctx.has_corrections) {
            (Some(c), _) => c,
            (None, false) => features,
            (None, true) => {
                skips.push(Skip::NoFeatures);
                continue;
            }
        };
        let (load_ratio, peak_n, impact_position_m, impact_position_true_m) = if d.flat.is_some() {
            let Some(t_imp) = rec.impact_time_ns.filter(|_| rec.impact_detected) else {
                skips.push(Skip::ImpactNotDetected);
                continue;
            };
            let Some(truth) = matched_strike(r, t_imp) else {
                skips.push(Skip::ImpactUnmatched);
                continue;
            };
            (
                truth.peak_contact_force_n / d.static_load_n,
                truth.peak_contact_force_n,
                rec.impact_position_m.or(Some(truth.position_m)),
                Some(truth.position_m),
            )
        } else {
            (
                r.load_ratio,
                r.peak_contact_force_n,
                rec.impact_position_m.filter(|_| rec.impact_detected),
                None,
            )
        };
        let w = &site.severity_weights;
        let severity = rec.severity.unwrap_or_else(|| {
            let c = corrected.to_array();
            w.peak * c[0] + w.rms * c[1] + w.rms_pp1 * c[2] + w.rms_pp2 * c[3]
        });
        rows.push(DatasetRow {
            index: item * 4 + wi as u64,
            flat: d.flat,
            flat_depth_m: d.flat.map_or(0.0, |f| f.depth_or_chord_m(radius)),
            speed_mps: v,
            speed_est_mps: Some(rec.speed_mps),
            static_load_n: d.static_load_n,
            static_load_est_n: rec.static_load_est_n,
            static_load_ext_n: None,
            strike_force_n: rec.strike_force_n.filter(|_| rec.impact_detected),
            strike_unloading_n: rec.strike_unloading_n.filter(|_| rec.impact_detected),
            impact_detected: rec.impact_detected,
            impact_position_m,
            impact_position_true_m,
            features_clipped: rec.flags.iter().any(flatd_model::model::rail_clipped),
            features,
            corrected_features: corrected,
            severity,
            load_ratio,
            peak_contact_force_n: peak_n,
        });
    }
    Ok((rows, skips))
}

/// The speed range drawn from: the options' range within the site's.
fn speed_window(site: &Site, opts: &DatasetOptions) -> [f64; 2] {
    [
        opts.speed_range_mps[0].max(site.vehicle.speed_range_mps[0]),
        opts.speed_range_mps[1].min(site.vehicle.speed_range_mps[1]),
    ]
}

/// Generates `opts.n` labelled rows for `site` (four wheels per simulated bogie; wheels that
/// give no usable row are skipped and counted in `header.n_skipped`). `progress(done, total)`
/// is called from the calling thread with rows done so far. Reproducible from `opts.seed`
/// whatever the thread count.
pub fn generate_dataset(
    site: &Site,
    corrections: Option<&CorrectionTable>,
    opts: &DatasetOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<Dataset, DatasetError> {
    let speed = speed_window(site, opts);
    if !(speed[0].is_finite() && speed[1] >= speed[0] && speed[0] > 0.0) {
        return Err(DatasetError::Option {
            name: "speed_range_mps",
            reason: format!(
                "{:?} does not overlap the site's {:?}",
                opts.speed_range_mps, site.vehicle.speed_range_mps
            ),
        });
    }
    let [l0, l1] = opts.length_range_m;
    if !(l0 > 0.0 && l1 >= l0 && l1.is_finite()) {
        return Err(DatasetError::Option {
            name: "length_range_m",
            reason: format!(
                "{:?} is not a range of positive lengths",
                opts.length_range_m
            ),
        });
    }
    if !(0.0..=1.0).contains(&opts.healthy_fraction) {
        return Err(DatasetError::Option {
            name: "healthy_fraction",
            reason: format!("{} outside 0..1", opts.healthy_fraction),
        });
    }
    if opts.n == 0 {
        return Err(DatasetError::Option {
            name: "n",
            reason: "must be at least 1".into(),
        });
    }
    let twin = TwinModel::new(
        site,
        &TwinOptions {
            threads: 1,
            ..opts.twin
        },
    )?;
    let mut analyzer = Analyzer::new(site, corrections.cloned())?;
    crate::strike::attach(&mut analyzer, site).map_err(|e| match e {
        crate::strike::StrikeSetupError::Twin(e) => DatasetError::Twin(e),
        crate::strike::StrikeSetupError::Dsp(e) => DatasetError::Dsp(e),
    })?;
    let ctx = Ctx {
        site,
        twin: &twin,
        analyzer: &analyzer,
        opts,
        speed,
        has_corrections: corrections.is_some(),
    };

    let threads = opts.threads.clamp(1, 16);
    let mut rows: Vec<DatasetRow> = Vec::with_capacity(opts.n);
    let mut skips: Vec<Skip> = Vec::new();
    let mut item0 = 0u64;
    // Give up when fewer than one wheel in ten yields a row.
    let max_items = (opts.n as u64).div_ceil(4) * 10 + 8;
    let reported = std::cell::Cell::new(0usize);
    while rows.len() < opts.n && item0 < max_items {
        let missing = opts.n - rows.len();
        let batch = (missing.div_ceil(4) as u64 + 1).min(64).max(threads as u64);
        let slots: Vec<Mutex<Option<ItemOut>>> = (0..batch).map(|_| Mutex::new(None)).collect();
        let next = AtomicUsize::new(0);
        let done = AtomicUsize::new(0);
        let work = || loop {
            let i = next.fetch_add(1, Ordering::SeqCst);
            if i >= batch as usize {
                break;
            }
            let out = simulate_item(&ctx, item0 + i as u64);
            if let Ok(mut s) = slots[i].lock() {
                *s = Some(out);
            }
            done.fetch_add(1, Ordering::SeqCst);
        };
        std::thread::scope(|sc| {
            for _ in 1..threads {
                sc.spawn(work);
            }
            loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i >= batch as usize {
                    break;
                }
                let out = simulate_item(&ctx, item0 + i as u64);
                if let Ok(mut s) = slots[i].lock() {
                    *s = Some(out);
                }
                // Rows so far plus the finished bogies of this batch at the yield seen so far
                // (half before any), kept monotonic and below the total; the exact count
                // follows at the end of the batch.
                let d = done.fetch_add(1, Ordering::SeqCst) + 1;
                let yield_est = if item0 > 0 {
                    rows.len() as f64 / (4.0 * item0 as f64)
                } else {
                    0.5
                };
                let est = (rows.len() + (4.0 * d as f64 * yield_est) as usize)
                    .min(opts.n.saturating_sub(1))
                    .max(reported.get());
                reported.set(est);
                progress(est, opts.n);
            }
        });
        for s in slots {
            let out = s
                .into_inner()
                .ok()
                .flatten()
                .ok_or_else(|| DatasetError::Option {
                    name: "threads",
                    reason: "a worker thread panicked".into(),
                })??;
            rows.extend(out.0);
            skips.extend(out.1);
        }
        item0 += batch;
        if rows.len() >= reported.get() {
            reported.set(rows.len().min(opts.n));
            progress(reported.get(), opts.n);
        }
    }
    if rows.len() < opts.n {
        let count = |k: Skip| skips.iter().filter(|s| **s == k).count();
        return Err(DatasetError::TooFewRows {
            rows: rows.len(),
            items: item0 as usize,
            skipped: skips.len(),
            why: format!(
                "axles not found {}, impact not detected {}, unmatched {}, no features {}",
                count(Skip::AxlesNotFound),
                count(Skip::ImpactNotDetected),
                count(Skip::ImpactUnmatched),
                count(Skip::NoFeatures)
            ),
        });
    }
    rows.truncate(opts.n);
    Ok(Dataset {
        header: DatasetHeader {
            flatd_dataset: DATASET_SCHEMA_VERSION,
            twin_version: TWIN_VERSION.to_string(),
            site_id: site.id.clone(),
            site_hash: site_hash(site),
            corrections_hash: corrections.map(|c| fnv1a(c.to_json().as_bytes())),
            seed: opts.seed,
            n_requested: opts.n,
            command_line: opts.command_line.clone(),
            n_skipped: skips.len(),
            n_skipped_by_reason: [
                ("axles_not_found", Skip::AxlesNotFound),
                ("impact_not_detected", Skip::ImpactNotDetected),
                ("impact_unmatched", Skip::ImpactUnmatched),
                ("no_features", Skip::NoFeatures),
            ]
            .into_iter()
            .map(|(k, s)| (k.to_string(), skips.iter().filter(|x| **x == s).count()))
            .collect(),
        },
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn site() -> Site {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml");
        Site::from_file(&p).expect("example site loads")
    }

    /// Log-uniform lengths put half the flats under the range's geometric mean (32 mm over
    /// 10-100 mm; uniform: 55 mm), stay inside the range, and use one random number per draw
    /// like the uniform ones, so a bogie's other draws (speed, loads, roughness) are the same
    /// under either distribution.
    #[test]
    fn log_uniform_lengths_favour_small_flats_and_leave_the_other_draws_alone() {
        let r = [0.010, 0.100];
        let median = |d: LengthDist| {
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut v: Vec<f64> = (0..4001).map(|_| d.draw(&mut rng, r)).collect();
            assert!(
                v.iter().all(|l| (r[0]..=r[1]).contains(l)),
                "{d:?} out of range"
            );
            v.sort_by(f64::total_cmp);
            v[2000]
        };
        let (m_log, m_uni) = (median(LengthDist::LogUniform), median(LengthDist::Uniform));
        assert!(
            (m_log / 0.001f64.sqrt() - 1.0).abs() < 0.05,
            "log-uniform median {m_log}"
        );
        assert!((m_uni / 0.055 - 1.0).abs() < 0.05, "uniform median {m_uni}");
        // The mixture's median solves (F_uni(m) + F_log(m)) / 2 = 1/2: 43.0 mm.
        let m_mix = median(LengthDist::Mixed);
        assert!((m_mix / 0.0430 - 1.0).abs() < 0.05, "mixed median {m_mix}");
        let next_after = |d: LengthDist| {
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            d.draw(&mut rng, r);
            rng.next_u64()
        };
        assert_eq!(
            next_after(LengthDist::LogUniform),
            next_after(LengthDist::Uniform)
        );
    }

    #[test]
    fn small_dataset_is_reproducible_and_labelled() {
        let site = site();
        // Healthy wheels at 90-120 km/h: the cheapest draws the DSP reliably separates into
        // axles (see the report on flats at low speed). Two bogies, run twice.
        let opts = DatasetOptions {
            n: 8,
            seed: 5,
            healthy_fraction: 1.0,
            speed_range_mps: [25.0, 33.3],
            ..DatasetOptions::default()
        };
        let a = generate_dataset(&site, None, &opts, &|_, _| {}).expect("generation");
        assert_eq!(a.rows.len(), 8);
        for r in &a.rows {
            assert!(r.speed_mps >= 25.0 && r.speed_mps <= 33.3);
            // No false impact on these healthy wheels (the issue allows 0.5 %: none of 8).
            assert!(r.flat.is_none() && !r.impact_detected && r.impact_position_m.is_none());
            // A label is a force ratio: at least the static share of a bounced wheel, at most
            // what a 100 mm flat can give (a few times the static load).
            assert!(
                r.load_ratio > 0.3 && r.load_ratio < 10.0,
                "row {}: ratio {}",
                r.index,
                r.load_ratio
            );
            assert!(r.features.peak_mps2 > 0.0);
        }
        let one = DatasetOptions {
            threads: 1,
            ..opts.clone()
        };
        let b = generate_dataset(&site, None, &one, &|_, _| {}).expect("generation");
        assert_eq!(a, b, "rows must not depend on the thread count");
    }

    /// Healthy bogies at low speed on noisy sensors, where the quasi-static signature (growing
    /// as v^2) is 2-3 times one sensor's low-passed noise: before the burst-band activity and
    /// the median axle stack (2026-12-14) neither passage opened (item 93: 27 km/h, 1.0 m/s^2
    /// RMS of noise) or no axle was found (item 42: 50 km/h, 1.3 m/s^2). Both axles, no false
    /// impact. The speed is checked only against gross errors (5 %): on these two it is off by
    /// -2.8 % and +2.6 %, above the 1 % (open, see docs/dataset.md).
    #[test]
    fn slow_noisy_healthy_bogies_find_both_axles() {
        let site = site();
        let opts = DatasetOptions {
            seed: 1,
            healthy_fraction: 1.0,
            ..DatasetOptions::default()
        };
        let twin = TwinModel::new(&site, &opts.twin).expect("twin");
        let analyzer = Analyzer::new(&site, None).expect("analyzer");
        let ctx = Ctx::uncorrected(&site, &twin, &analyzer, &opts);
        for item in [93u64, 42] {
            let bogie = simulate_bogie(&ctx, item).expect("simulation");
            let (records, _) = run_analyzer(&analyzer, &bogie.channels, site.fs_hz);
            assert_eq!(records.len(), 4, "item {item}: {} records", records.len());
            for r in &records {
                let e = r.speed_mps / bogie.v - 1.0;
                assert!(
                    e.abs() < 0.05,
                    "item {item}: speed error {:.2} %",
                    100.0 * e
                );
                assert!(!r.impact_detected, "item {item}: false impact");
            }
        }
    }

    /// Once-per-turn evidence (`AnalyzerOptions::impact_confirm_ratio`): data-set bogies at
    /// 105-114 km/h (seed 1, healthy) whose roughness gave one wheel a single burst over the
    /// threshold (ratios 15.3 and 25.5, no burst a turn away) report no impact; weak strikes of
    /// small flats (seed 1, one flat axle: load ratio 1.15 and 1.40, burst ratios 16.9 and 12.5)
    /// are kept, because the flat struck a turn before or after too.
    #[test]
    fn single_roughness_bursts_are_not_impacts_and_weak_flats_are() {
        let site = site();
        let analyzer = Analyzer::new(&site, None).expect("analyzer");
        for (healthy, items) in [(1.0, [1u64, 21]), (0.0, [75, 69])] {
            let opts = DatasetOptions {
                seed: 1,
                healthy_fraction: healthy,
                ..DatasetOptions::default()
            };
            let twin = TwinModel::new(&site, &opts.twin).expect("twin");
            let ctx = Ctx::uncorrected(&site, &twin, &analyzer, &opts);
            for item in items {
                let bogie = simulate_bogie(&ctx, item).expect("simulation");
                let (records, _) = run_analyzer(&analyzer, &bogie.channels, site.fs_hz);
                assert_eq!(records.len(), 4, "item {item}: {} records", records.len());
                assert_impact_on_flat_wheels_only(item, &bogie, &records);
            }
        }
    }

    /// Every wheel of a simulated bogie has an impact in its record exactly when it is flat.
    fn assert_impact_on_flat_wheels_only(
        item: u64,
        bogie: &Bogie,
        records: &[flatd_types::WheelRecord],
    ) {
        for (d, _) in &bogie.results {
            let r = records
                .iter()
                .find(|r| r.axle_index as usize == d.axle && r.side == d.side)
                .expect("record");
            assert_eq!(
                r.impact_detected,
                d.flat.is_some(),
                "item {item} axle {} {:?}: impact {} on a {} wheel",
                d.axle,
                d.side,
                r.impact_detected,
                if d.flat.is_some() { "flat" } else { "healthy" }
            );
        }
    }

    /// Heavy flats ring on all sensors at once and pulled the stack's speed by +18 %, -26 % and
    /// +82 % on these seed-1 bogies (67, 65 and 68 km/h, load ratios 2.7-5.5). With the wrong
    /// speed the trajectories are wrong: the flats' strikes went to the healthy axle (two false
    /// impacts each, and on item 48 the flat axle was not found at all). The flats' own strike
    /// period keeps the speed within the worn-wheel window of the nominal wheel's.
    #[test]
    fn heavy_flats_do_not_pull_the_speed() {
        let site = site();
        let analyzer = Analyzer::new(&site, None).expect("analyzer");
        let opts = DatasetOptions {
            seed: 1,
            healthy_fraction: 0.0,
            ..DatasetOptions::default()
        };
        let twin = TwinModel::new(&site, &opts.twin).expect("twin");
        let ctx = Ctx::uncorrected(&site, &twin, &analyzer, &opts);
        for item in [83u64, 96, 48] {
            let bogie = simulate_bogie(&ctx, item).expect("simulation");
            let (records, _) = run_analyzer(&analyzer, &bogie.channels, site.fs_hz);
            assert_eq!(records.len(), 4, "item {item}: {} records", records.len());
            for r in &records {
                let e = r.speed_mps / bogie.v - 1.0;
                // The window: 0.88-1.04 of the nominal wheel's strike speed.
                assert!(
                    (-0.12..=0.04).contains(&e),
                    "item {item}: speed error {:.2} %",
                    100.0 * e
                );
                // The record says that its speed was bounded, not measured to 1 %.
                assert!(
                    r.flags
                        .iter()
                        .any(|f| f.code == flatd_types::FlagCode::AxleTrackingPoor
                            && f.detail.contains("strike period")),
                    "item {item}: flags {:?}",
                    r.flags
                );
            }
            assert_impact_on_flat_wheels_only(item, &bogie, &records);
        }
    }

    /// Lone healthy bogies at 26-37 km/h whose quasi-static signatures stood only 1.8-2.4 times
    /// the noisiest channel's low-passed noise deviation in the stack (seed-1 items 8, 15, 20
    /// of the healthy set): one or both axles were lost under the old candidate threshold of
    /// 2.5 deviations. The stack is the median of the channels bounded by three times the
    /// second smallest, so noise alone seldom reaches one deviation; both axles are found now.
    #[test]
    fn weak_low_speed_bogies_keep_both_axles() {
        let site = site();
        let analyzer = Analyzer::new(&site, None).expect("analyzer");
        let opts = DatasetOptions {
            seed: 1,
            healthy_fraction: 1.0,
            ..DatasetOptions::default()
        };
        let twin = TwinModel::new(&site, &opts.twin).expect("twin");
        let ctx = Ctx::uncorrected(&site, &twin, &analyzer, &opts);
        for item in [8u64, 15, 20] {
            let bogie = simulate_bogie(&ctx, item).expect("simulation");
            let (records, _) = run_analyzer(&analyzer, &bogie.channels, site.fs_hz);
            assert_eq!(records.len(), 4, "item {item}: {} records", records.len());
            let axles: std::collections::BTreeSet<u32> =
                records.iter().map(|r| r.axle_index).collect();
            assert_eq!(axles.len(), 2, "item {item}: axles {axles:?}");
            assert_impact_on_flat_wheels_only(item, &bogie, &records);
        }
    }
}

/// A number from the environment variable `k`, else `d` (the diagnostic tests' knobs).
#[cfg(test)]
fn env_u64(k: &str, d: u64) -> u64 {
    std::env::var(k)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(d)
}

#[cfg(test)]
mod debug {
    use super::*;

    #[test]
    #[ignore = "generates a data set: FLATD_DS_N rows, FLATD_DS_SEED, to FLATD_DS_OUT"]
    fn generate_to_file() {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml");
        let site = Site::from_file(&p).unwrap();
        let env = env_u64;
        let opts = DatasetOptions {
            n: env("FLATD_DS_N", 40) as usize,
            seed: env("FLATD_DS_SEED", 1),
            command_line: "cargo test -p flatd-offline generate_to_file -- --ignored".into(),
            ..DatasetOptions::default()
        };
        let t0 = std::time::Instant::now();
        let r = generate_dataset(&site, None, &opts, &|d, n| eprint!("\r{d}/{n}"));
        eprintln!("\n{:.1} s", t0.elapsed().as_secs_f64());
        match r {
            Ok(ds) => {
                eprintln!("rows {} skipped {}", ds.rows.len(), ds.header.n_skipped);
                let out = std::env::var("FLATD_DS_OUT")
                    .unwrap_or_else(|_| "/tmp/flatd-dataset.jsonl".into());
                ds.save(std::path::Path::new(&out)).unwrap();
            }
            Err(e) => eprintln!("error: {e}"),
        }
    }

    #[test]
    #[ignore = "diagnostic print of one bogie's DSP records"]
    fn print_one_item() {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml");
        let site = Site::from_file(&p).unwrap();
        let bays: usize = std::env::var("FLATD_DEBUG_BAYS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(4);
        let env_u = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<u64>().ok());
        // FLATD_DEBUG_SEED / FLATD_DEBUG_ITEM: one bogie of a data set made with the default
        // options (the README's commands: healthy fraction 0); else the historic item.
        let replay_seed = env_u("FLATD_DEBUG_SEED");
        let item = env_u("FLATD_DEBUG_ITEM").unwrap_or(0);
        let mut opts = match replay_seed {
            Some(seed) => DatasetOptions {
                seed,
                ..DatasetOptions::default()
            },
            None => DatasetOptions {
                n: 4,
                seed: 5,
                noise_rms_mps2: [0.2, 0.2],
                ..DatasetOptions::default()
            },
        };
        if replay_seed.is_none() {
            opts.twin.bays_before_after = bays;
        }
        opts.healthy_fraction = std::env::var("FLATD_DEBUG_HEALTHY")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(if replay_seed.is_some() { 0.0 } else { 0.15 });
        let v: f64 = std::env::var("FLATD_DEBUG_SPEED")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0);
        let twin = TwinModel::new(&site, &opts.twin).unwrap();
        let analyzer = Analyzer::new(&site, None).unwrap();
        let ctx = Ctx {
            site: &site,
            twin: &twin,
            analyzer: &analyzer,
            opts: &opts,
            speed: if v > 0.0 {
                [v, v]
            } else if replay_seed.is_some() {
                speed_window(&site, &opts)
            } else {
                [20.0 / 3.6, 33.0]
            },
            has_corrections: false,
        };
        DEBUG.with(|d| d.set(true));
        let out = simulate_item(&ctx, item).unwrap();
        eprintln!("{:?}", out.1);
    }

    /// Per-strike truth of the `axle_yield` bogies, for `scripts/band_information.py`: writes
    /// `FLATD_YIELD_CACHE/s{seed}-{item}.strikes.json` (per wheel: static load, flat as (shape,
    /// length, depth), and every strike as (t_ns, position_m, peak_contact_force_n)) for items
    /// 0..100 of `FLATD_YIELD_SEED` with the harness' options (healthy fraction 0). The bogies
    /// are re-simulated (about 5 min per 100 on one core).
    #[test]
    #[ignore = "diagnostic: per-strike truth of the yield bogies"]
    fn strike_truth_dump() {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml");
        let site = Site::from_file(&p).unwrap();
        let seed: u64 = std::env::var("FLATD_YIELD_SEED")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(1);
        let opts = DatasetOptions {
            seed,
            healthy_fraction: 0.0,
            ..DatasetOptions::default()
        };
        let twin = TwinModel::new(&site, &opts.twin).unwrap();
        let analyzer = Analyzer::new(&site, None).unwrap();
        let ctx = Ctx::uncorrected(&site, &twin, &analyzer, &opts);
        let dir = std::path::PathBuf::from(
            std::env::var("FLATD_YIELD_CACHE").unwrap_or_else(|_| "/tmp/flatd-items".into()),
        );
        std::fs::create_dir_all(&dir).unwrap();
        for item in 0..100u64 {
            let bg = simulate_bogie(&ctx, item).unwrap();
            let w: Vec<_> = bg
                .results
                .iter()
                .map(|(d, r)| {
                    (
                        d.static_load_n,
                        d.flat
                            .map(|f| (format!("{:?}", f.shape), f.length_m, f.depth_m)),
                        r.impacts
                            .iter()
                            .map(|i| (i.t_ns, i.position_m, i.peak_contact_force_n))
                            .collect::<Vec<_>>(),
                    )
                })
                .collect();
            std::fs::write(
                dir.join(format!("s{seed}-{item}.strikes.json")),
                serde_json::to_string(&w).unwrap(),
            )
            .unwrap();
        }
    }

    /// Axle and impact yield of a range of bogies of a data set with the default options
    /// (healthy fraction 0, the README's), the simulated channels cached on disk so that a DSP
    /// change is re-measured in seconds: `FLATD_YIELD_SEED` (1), `FLATD_YIELD_ITEMS` ("0..100"),
    /// `FLATD_YIELD_CACHE` (/tmp/flatd-items), `FLATD_YIELD_NOTES=1` prints the passage notes of
    /// the bogies whose axles were not found.
    #[test]
    #[ignore = "diagnostic: DSP yield on cached twin bogies"]
    fn axle_yield() {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml");
        let site = Site::from_file(&p).unwrap();
        let env_s = |k: &str| std::env::var(k).ok();
        let seed: u64 = env_s("FLATD_YIELD_SEED")
            .and_then(|v| v.parse().ok())
            .unwrap_or(1);
        let (i0, i1): (u64, u64) = env_s("FLATD_YIELD_ITEMS")
            .and_then(|v| {
                let (a, b) = v.split_once("..")?;
                Some((a.parse().ok()?, b.parse().ok()?))
            })
            .unwrap_or((0, 100));
        let dir = std::path::PathBuf::from(
            env_s("FLATD_YIELD_CACHE").unwrap_or_else(|| "/tmp/flatd-items".into()),
        );
        let notes = env_s("FLATD_YIELD_NOTES");
        let notes_all = notes.as_deref() == Some("2");
        let impacts_all = notes.as_deref() == Some("3");
        let notes = notes.is_some();
        std::fs::create_dir_all(&dir).unwrap();
        let healthy: f64 = env_s("FLATD_YIELD_HEALTHY")
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0);
        let opts = DatasetOptions {
            seed,
            healthy_fraction: healthy,
            ..DatasetOptions::default()
        };
        let twin = TwinModel::new(&site, &opts.twin).unwrap();
        let analyzer = Analyzer::new(&site, None).unwrap();
        let ctx = Ctx::uncorrected(&site, &twin, &analyzer, &opts);
        // Per wheel: axle, side is left, flat, ratio, strike times (ns).
        type Wheel = (usize, bool, bool, f64, Vec<i64>);
        // Speed, wheels, channels.
        type Cached = (f64, Vec<Wheel>, [Vec<f32>; N_CHANNELS]);
        // Item, printed line, axles found, flat wheels, flats detected.
        type Line = (u64, String, bool, usize, usize);
        let load = |item: u64| -> Cached {
            let base = if healthy > 0.0 {
                dir.join(format!(
                    "s{seed}-h{}-{item}",
                    healthy.to_string().replace('.', "p")
                ))
            } else {
                dir.join(format!("s{seed}-{item}"))
            };
            let meta = base.with_extension("json");
            let bin = base.with_extension("f32");
            if let (Ok(m), Ok(b)) = (std::fs::read_to_string(&meta), std::fs::read(&bin)) {
                let (v, wheels): (f64, Vec<Wheel>) = serde_json::from_str(&m).unwrap();
                let n = b.len() / 4 / N_CHANNELS;
                let ch = std::array::from_fn(|c| {
                    (0..n)
                        .map(|k| {
                            let o = 4 * (c * n + k);
                            f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
                        })
                        .collect()
                });
                return (v, wheels, ch);
            }
            let bg = simulate_bogie(&ctx, item).unwrap();
            let wheels: Vec<_> = bg
                .results
                .iter()
                .map(|(d, r)| {
                    (
                        d.axle,
                        d.side == Side::Left,
                        d.flat.is_some(),
                        r.load_ratio,
                        r.impacts.iter().map(|i| i.t_ns).collect::<Vec<_>>(),
                    )
                })
                .collect();
            std::fs::write(&meta, serde_json::to_string(&(bg.v, &wheels)).unwrap()).unwrap();
            let mut bytes = Vec::new();
            for c in &bg.channels {
                for x in c {
                    bytes.extend_from_slice(&x.to_le_bytes());
                }
            }
            std::fs::write(&bin, bytes).unwrap();
            (bg.v, wheels, bg.channels)
        };
        let items: Vec<u64> = (i0..i1).collect();
        let next = AtomicUsize::new(0);
        let out: Mutex<Vec<Line>> = Mutex::new(Vec::new());
        let work = || loop {
            let i = next.fetch_add(1, Ordering::SeqCst);
            let Some(&item) = items.get(i) else { break };
            let (v, wheels, ch) = load(item);
            let (records, last) = run_analyzer(&analyzer, &ch, site.fs_hz);
            let n_axles = records.iter().map(|r| r.axle_index + 1).max().unwrap_or(0);
            let ok = n_axles == 2 && records.len() == 4;
            let (mut n_flat, mut n_det) = (0, 0);
            let mut line = format!("item {item:4} v {:6.1} km/h", v * 3.6);
            let mut n_false = 0;
            // The strongest strike given to a wheel: (burst ratio, once-per-turn partner).
            let ev = |axle: usize, side: Side| -> String {
                last.as_ref()
                    .and_then(|pa| {
                        pa.impacts
                            .iter()
                            .filter(|i| i.axle_index == Some(axle as u32) && i.side == side)
                            .max_by(|a, b| a.energy_ratio.total_cmp(&b.energy_ratio))
                    })
                    .map(|i| format!(" [r {:.1} p {:.1}]", i.energy_ratio, i.partner_ratio))
                    .unwrap_or_default()
            };
            for (axle, left, flat, ratio, strikes) in &wheels {
                if !flat {
                    let side = if *left { Side::Left } else { Side::Right };
                    let hit = records.iter().any(|r| {
                        r.axle_index as usize == *axle && r.side == side && r.impact_detected
                    });
                    if hit {
                        line += &format!(
                            " | FALSE a{axle}{} ratio {ratio:5.2}{}",
                            if *left { 'L' } else { 'R' },
                            ev(*axle, side)
                        );
                    }
                    n_false += usize::from(hit);
                    continue;
                }
                n_flat += 1;
                let side = if *left { Side::Left } else { Side::Right };
                let rec = records
                    .iter()
                    .find(|r| r.axle_index as usize == *axle && r.side == side);
                let det = rec.is_some_and(|r| r.impact_detected);
                n_det += usize::from(det);
                line += &format!(
                    " | a{axle}{} ratio {ratio:5.2} strikes {} {}{}",
                    if *left { 'L' } else { 'R' },
                    strikes.len(),
                    if det { "hit" } else { "MISS" },
                    ev(*axle, side)
                );
            }
            let sp: Vec<String> = records
                .iter()
                .filter(|r| r.side == Side::Left)
                .map(|r| format!("{:+.2}%", 100.0 * (r.speed_mps / v - 1.0)))
                .collect();
            line += &format!(
                " | axles {n_axles} records {} false impacts {n_false} speed err {sp:?}",
                records.len()
            );
            if let Some(pa) = last.as_ref().filter(|_| notes_all || (!ok && notes)) {
                line += &format!("\n    notes {:?}", pa.notes);
            }
            if let Some(pa) = last.as_ref().filter(|_| impacts_all) {
                for (axle, left, flat, _, strikes) in &wheels {
                    line += &format!(
                        "\n    truth a{axle}{} flat {flat} strikes {:?}",
                        if *left { 'L' } else { 'R' },
                        strikes.iter().map(|t| *t as f64 * 1e-9).collect::<Vec<_>>()
                    );
                }
                for a in &pa.axles {
                    line += &format!("\n    axle {a:?}");
                }
                for i in &pa.impacts {
                    line += &format!(
                        "\n    impact t {:.4} {:?} axle {:?} pos {:.2} r {:.1} p {:.1}",
                        i.t_ns as f64 * 1e-9,
                        i.side,
                        i.axle_index,
                        i.position_m,
                        i.energy_ratio,
                        i.partner_ratio
                    );
                }
            }
            out.lock().unwrap().push((item, line, ok, n_flat, n_det));
        };
        std::thread::scope(|sc| {
            sc.spawn(work);
            work();
        });
        let mut out = out.into_inner().unwrap();
        out.sort_by_key(|o| o.0);
        let (mut n_ok, mut nf, mut nd) = (0, 0, 0);
        for (_, line, ok, f, d) in &out {
            eprintln!("{}{line}", if *ok { "  " } else { "X " });
            n_ok += usize::from(*ok);
            if *ok {
                nf += f;
                nd += d;
            }
        }
        eprintln!(
            "yield: axles found on {n_ok} of {} bogies; flats detected {nd} of {nf} on those",
            out.len()
        );
    }
}

#[cfg(test)]
thread_local! {
    /// Set by the diagnostic test: print the DSP's view of each simulated bogie.
    static DEBUG: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// The load ratio's error budget on the twin: how much of the `1 + strike / load` error each of
/// the DSP's readings costs (docs/model.md, session 31).
#[cfg(test)]
mod budget {
    use super::*;
    use flatd_dsp::{SensorWindow, StrikeEstimator, StrikeOptions};
    use std::sync::Arc;

    /// One flat wheel's readings against the truth.
    struct BudgetRow {
        /// True load ratio (the label).
        ratio: f64,
        /// ln(contact load / true static load): the model's load input against the truth.
        ln_load: f64,
        /// ln(strike / true dynamic force) as the DSP read it (its located position and
        /// impact time).
        ln_strike_dsp: f64,
        /// The same deconvolution at the true position, from windows cut at the true strike
        /// time, of the same recorded channels (the clipped sensors left out as the DSP does).
        ln_strike_true_x: f64,
        /// The same, of this wheel's own noise-free, unclipped signals (no other wheel).
        ln_strike_own: f64,
    }

    /// The deconvolution at `x_m` of windows `(position, samples, range)`, those that reach
    /// their sensor's range left out, or `None` with no window left. (The DSP leaves out the
    /// sensors that saturated in the feature window, against its plan's saturation level; this
    /// looks at the strike window against the range, close enough for a budget.)
    fn read(est: &StrikeEstimator, wins: &[(f64, Vec<f64>, f64)], x_m: f64, v: f64) -> Option<f64> {
        let sw: Vec<SensorWindow<'_>> = wins
            .iter()
            .filter(|(_, w, range)| w.iter().all(|a| a.abs() < range * 0.9999))
            .map(|(x, w, _)| SensorWindow {
                x_m: *x,
                accel_mps2: w,
            })
            .collect();
        if sw.is_empty() {
            return None;
        }
        est.read_at(x_m, &sw, v).ok().map(|r| r.force_n.max(100.0))
    }

    fn budget_rows(site: &Site, opts: &DatasetOptions, bogies: u64) -> Vec<BudgetRow> {
        let twin = TwinModel::new(site, &opts.twin).expect("twin");
        let mut analyzer = Analyzer::new(site, None).expect("analyzer");
        crate::strike::attach(&mut analyzer, site).expect("strike transfer");
        let so = StrikeOptions::default();
        let est = StrikeEstimator::new(
            Arc::new(crate::strike::TwinStrikeTransfer::new(site, &so).expect("transfer")),
            so,
            site.fs_hz,
        )
        .expect("estimator");
        let ctx = Ctx {
            site,
            twin: &twin,
            analyzer: &analyzer,
            opts,
            speed: speed_window(site, opts),
            has_corrections: false,
        };
        let fs = site.fs_hz;
        let one = |item: u64| -> Vec<BudgetRow> {
            let bogie = simulate_bogie(&ctx, item).expect("bogie");
            let (records, _) = run_analyzer(&analyzer, &bogie.channels, fs);
            let mut out = Vec::new();
            for (d, r) in &bogie.results {
                if d.flat.is_none() {
                    continue;
                }
                let Some(rec) = records.iter().find(|x| {
                    x.axle_index as usize == d.axle && x.side == d.side && x.impact_detected
                }) else {
                    continue;
                };
                let (Some(t_imp), Some(s_dsp), Some(load)) = (
                    rec.impact_time_ns,
                    rec.strike_force_n,
                    rec.static_load_est_n,
                ) else {
                    continue;
                };
                let Some(truth) = matched_strike(r, t_imp) else {
                    continue;
                };
                let clipped = rec.flags.iter().any(flatd_model::model::rail_clipped);
                let dyn_n = truth.peak_contact_force_n - d.static_load_n;
                if clipped || dyn_n <= 0.0 {
                    continue;
                }
                let rail: Vec<&flatd_types::Sensor> =
                    site.sensors.iter().filter(|s| s.rail == d.side).collect();
                // Windows cut at the true strike time (the impact at the window's pre samples).
                let k0 = (truth.t_ns as f64 * fs / 1e9).round() as i64 - est.pre_samples() as i64;
                let span = k0..k0 + est.window_samples() as i64;
                let recorded: Vec<(f64, Vec<f64>, f64)> = rail
                    .iter()
                    .map(|s| {
                        let ch = &bogie.channels[s.channel];
                        let w = span
                            .clone()
                            .map(|i| {
                                usize::try_from(i)
                                    .ok()
                                    .and_then(|i| ch.get(i))
                                    .map_or(0.0, |&a| f64::from(a))
                            })
                            .collect();
                        (s.position_m, w, s.range_mps2)
                    })
                    .collect();
                let own: Vec<(f64, Vec<f64>, f64)> = rail
                    .iter()
                    .filter_map(|s| {
                        let j = r.sensor_channels.iter().position(|&c| c == s.channel)?;
                        let a = &r.accel_mps2[j];
                        let w = span
                            .clone()
                            .map(|i| {
                                usize::try_from(i - r.first_sample)
                                    .ok()
                                    .and_then(|i| a.get(i))
                                    .map_or(0.0, |&x| f64::from(x))
                            })
                            .collect();
                        Some((s.position_m, w, f64::INFINITY))
                    })
                    .collect();
                let x_t = truth.position_m;
                let (Some(s_true), Some(s_own)) = (
                    read(&est, &recorded, x_t, bogie.v),
                    read(&est, &own, x_t, bogie.v),
                ) else {
                    continue;
                };
                let contact = flatd_model::inputs::contact_load(
                    load,
                    Some(s_dsp),
                    rec.strike_unloading_n,
                    false,
                );
                out.push(BudgetRow {
                    ratio: truth.peak_contact_force_n / d.static_load_n,
                    ln_load: (contact / d.static_load_n).ln(),
                    ln_strike_dsp: (s_dsp.max(100.0) / dyn_n).ln(),
                    ln_strike_true_x: (s_true / dyn_n).ln(),
                    ln_strike_own: (s_own / dyn_n).ln(),
                });
            }
            out
        };
        let next = AtomicUsize::new(0);
        let parts: Vec<Vec<BudgetRow>> = std::thread::scope(|sc| {
            let hs: Vec<_> = (0..2)
                .map(|_| {
                    sc.spawn(|| {
                        let mut v = Vec::new();
                        loop {
                            let i = next.fetch_add(1, Ordering::SeqCst) as u64;
                            if i >= bogies {
                                break v;
                            }
                            v.push((i, one(i)));
                        }
                    })
                })
                .collect();
            let mut all: Vec<(u64, Vec<BudgetRow>)> = hs
                .into_iter()
                .flat_map(|h| h.join().expect("worker"))
                .collect();
            all.sort_by_key(|(i, _)| *i);
            all.into_iter().map(|(_, v)| v).collect()
        });
        parts.into_iter().flatten().collect()
    }

    fn rms(v: impl Iterator<Item = f64>) -> f64 {
        let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
        (s / n.max(1) as f64).sqrt()
    }

    /// The error of `1 + strike / load` on flat wheels, with the load's error scaled by
    /// `k_load` and the strike's error between its true-position reading and the DSP's scaled
    /// by `k_x` (1, 1: the DSP as it is; 0, 0: the true load and position).
    fn formula_rmse(rows: &[BudgetRow], k_load: f64, k_x: f64, own: bool) -> f64 {
        rms(rows.iter().map(|r| {
            let e = if own {
                r.ln_strike_own
            } else {
                r.ln_strike_true_x + k_x * (r.ln_strike_dsp - r.ln_strike_true_x)
            };
            let est = 1.0 + (r.ratio - 1.0) * e.exp() / (k_load * r.ln_load).exp();
            est - r.ratio
        }))
    }

    /// Where the load ratio's error comes from. On twin bogies through the operational DSP
    /// (the data set's draws, every wheel of the flat axle flat), the ratio read as `1 +
    /// strike / contact load` is split into its two readings: the load (the weighing and the
    /// unloading, against the twin's static load) and the strike (the deconvolution at the
    /// DSP's located position, against the same deconvolution at the true position and time,
    /// and of the wheel's own signals alone). Measured 25 Dec (session 31) on the seed-3
    /// 77-bogie draw (`FLATD_BUDGET_SEED=3 FLATD_BUDGET_BOGIES=77`, 143 flat wheels whose rail
    /// did not clip): load ln RMS 5.4 %, strike 2.82 % as read, 2.24 % at the true position,
    /// 2.01 % alone; the formula's RMSE 0.115 as read, 0.059 with the true load, 0.041 with
    /// the true load and position, 0.035 alone (issue 6's bar: 0.043). With session 31's
    /// unloading (its trough's mean) the load is 4.6 % off and the formula 0.100 as read. The
    /// test's own draw (seed 11, 24 bogies, 46 wheels, about 20 s) is smaller; its figures
    /// print.
    #[test]
    fn load_ratio_error_budget() {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml");
        let site = Site::from_file(&p).expect("example site");
        let env = env_u64;
        let opts = DatasetOptions {
            seed: env("FLATD_BUDGET_SEED", 11),
            healthy_fraction: 0.0,
            ..DatasetOptions::default()
        };
        let rows = budget_rows(&site, &opts, env("FLATD_BUDGET_BOGIES", 24));
        let n = rows.len();
        assert!(n >= 20, "only {n} flat wheels read");
        let (l, sd, st, so) = (
            rms(rows.iter().map(|r| r.ln_load)),
            rms(rows.iter().map(|r| r.ln_strike_dsp)),
            rms(rows.iter().map(|r| r.ln_strike_true_x)),
            rms(rows.iter().map(|r| r.ln_strike_own)),
        );
        eprintln!(
            "{n} flat wheels: ln RMS of the contact load {l:.4}; of the strike as read {sd:.4}, at the true position {st:.4}, alone {so:.4}"
        );
        eprintln!("RMSE of 1 + strike / load; rows: load error x k_L; columns: the strike's position error x k_x (own: the wheel's own signals at its true position)");
        eprintln!("        k_x 1.00  0.75  0.50  0.25  0.00   own");
        let mut table = Vec::new();
        for k_l in [1.0, 0.75, 0.5, 0.25, 0.0] {
            let row: Vec<f64> = [1.0, 0.75, 0.5, 0.25, 0.0]
                .iter()
                .map(|&k_x| formula_rmse(&rows, k_l, k_x, false))
                .chain([formula_rmse(&rows, k_l, 0.0, true)])
                .collect();
            eprintln!(
                "k_L {k_l:.2}    {}",
                row.iter()
                    .map(|v| format!("{v:.3}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
            table.push(row);
        }
        // With the true load and position the formula is closer than as the DSP reads it, and
        // the strike at the true position closer than at the located one. (The true load
        // alone need not help a small draw: the two readings' errors partly cancel. On seed
        // 11 it does not, 0.111 -> 0.114.) A DSP whose located strike were as good as the
        // true position would fail here and move this budget. The wheel's own signals carry
        // no neighbour and no noise, so they should read at least as well as the recording at
        // the true position; the small allowances (0.005 in the ratio, 0.003 in ln) are for
        // the recording's clipped sensors, which the own-signal reading keeps and the other
        // leaves out (on the seed-11 and seed-3 draws own is the better by 0.009 / 0.006 and
        // 0.0009 / 0.0023).
        let (dsp, exact, own) = (table[0][0], table[4][4], table[4][5]);
        assert!(
            dsp > exact && exact >= own - 0.005,
            "budget out of order: as read {dsp:.3}, true load and position {exact:.3}, own signals {own:.3}"
        );
        assert!(
            sd > st && st >= so - 0.003,
            "strike ln RMS out of order: read {sd:.4}, true position {st:.4}, alone {so:.4}"
        );
    }
}
