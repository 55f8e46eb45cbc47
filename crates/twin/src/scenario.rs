//! Scenarios (`docs/scenario.md`): a site, trains (speed, direction, cars, loads, flats), roughness
//! and sensor noise, simulated into one six-channel site recording with ground truth. Each wheel
//! runs independently on its rail's linear track and the wheels' sensor signals are superposed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use flatd_types::{
    FlatShape, FlatSpec, Orientation, PassageTruth, Side, Site, VehicleTag, WheelTruth, N_CHANNELS,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::sim::{TwinModel, TwinOptions, WheelResult, WheelRun};
use crate::wheel::RoughnessSpec;
use crate::TwinError;

/// A scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Site file, relative to the scenario file.
    pub site: PathBuf,
    /// Master seed: roughness phases and sensor noise derive from it.
    #[serde(default)]
    pub seed: u64,
    /// Time of the recording grid origin, ns (sample k lies at `t0_ns + k / fs`).
    #[serde(default)]
    pub t0_ns: i64,
    /// Noise-only time before the first wheel's signal, s.
    #[serde(default = "default_lead")]
    pub lead_in_s: f64,
    /// Noise-only time after the last wheel's signal, s.
    #[serde(default = "default_lead")]
    pub tail_s: f64,
    /// Numerical options (defaults: the validated set).
    #[serde(default)]
    pub options: TwinOptions,
    /// Combined wheel/rail roughness of every wheel (seed derived per wheel). Absent: smooth.
    #[serde(default)]
    pub roughness: Option<ScenarioRoughness>,
    /// Sensor noise, quantisation and saturation. Absent: none, but saturation at the range.
    #[serde(default)]
    pub noise: NoiseSpec,
    /// Car types by name.
    #[serde(default)]
    pub vehicles: BTreeMap<String, CarType>,
    /// Trains in time order.
    pub trains: Vec<TrainSpec>,
    /// Hidden effects (the discrepancy work's seam; none are implemented yet, any entry is
    /// rejected).
    #[serde(default)]
    pub hidden: Hidden,
}

fn default_lead() -> f64 {
    0.2
}

/// Hidden effects applied to the signals but not to the truth (for the discrepancy workflow).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Hidden {
    /// Effects; none exist yet.
    #[serde(default)]
    pub effects: Vec<HiddenEffect>,
}

/// A hidden effect. No variants yet: the discrepancy issue adds them (pad law change, voided
/// sleeper, mount resonance, ...).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HiddenEffect {}

/// `[roughness]` of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioRoughness {
    /// Level offset on the spectrum, dB.
    #[serde(default)]
    pub offset_db: f64,
    /// Shortest wavelength, m.
    #[serde(default = "min_wl")]
    pub min_wavelength_m: f64,
    /// Longest wavelength, m.
    #[serde(default = "max_wl")]
    pub max_wavelength_m: f64,
}

fn min_wl() -> f64 {
    0.01
}
fn max_wl() -> f64 {
    0.5
}

/// `[noise]` of a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSpec {
    /// White Gaussian sensor noise, RMS m/s^2 (0 = none).
    #[serde(default)]
    pub accel_rms_mps2: f64,
    /// ADC resolution over the sensor's full range (+-range), bits (absent = no quantisation).
    #[serde(default)]
    pub adc_bits: Option<u32>,
    /// Clip at the sensor range.
    #[serde(default = "yes")]
    pub saturate: bool,
}

fn yes() -> bool {
    true
}

impl Default for NoiseSpec {
    fn default() -> Self {
        Self {
            accel_rms_mps2: 0.0,
            adc_bits: None,
            saturate: true,
        }
    }
}

/// A car type: geometry and default loads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CarType {
    /// Length over couplers, m.
    pub length_m: f64,
    /// Distance between bogie centres, m.
    pub bogie_centres_m: f64,
    /// Axle spacing within a bogie, m.
    pub bogie_wheelbase_m: f64,
    /// Static load of every wheel of this car, N (absent: the site's vehicle default).
    #[serde(default)]
    pub wheel_load_n: Option<f64>,
    /// Unsprung mass per wheel, kg (absent: the site's default).
    #[serde(default)]
    pub unsprung_mass_kg: Option<f64>,
}

/// `[[trains]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSpec {
    /// Time the leading axle passes x = 0, s after `t0_ns`.
    pub t_origin_s: f64,
    /// Speed, km/h (give this or `speed_mps`).
    #[serde(default)]
    pub speed_kmh: Option<f64>,
    /// Speed, m/s.
    #[serde(default)]
    pub speed_mps: Option<f64>,
    /// +1 along site x, -1 against it.
    #[serde(default = "plus")]
    pub direction: i8,
    /// Car types from the leading car.
    pub cars: Vec<String>,
    /// Scale on every static load of this train (a loaded or empty run of the same vehicle).
    #[serde(default = "one")]
    pub load_scale: f64,
    /// Per-wheel static-load overrides.
    #[serde(default)]
    pub loads: Vec<WheelLoad>,
    /// Flats.
    #[serde(default)]
    pub flats: Vec<FlatEntry>,
    /// External identity of each car, from the leading car, as its RFID/AEI tag gives it
    /// (written on `/flatd/vehicle_tags`). Absent: `t<train>-c<car>`, unique per car. The same
    /// id in two trains is the same vehicle seen twice.
    #[serde(default)]
    pub vehicle_ids: Vec<String>,
    /// Indices of the cars (from the leading car, 0-based) that run reversed: their end 2
    /// leads. Their tag says so; the signals are those of the symmetric car either way.
    #[serde(default)]
    pub reversed_cars: Vec<usize>,
    /// Indices of the cars whose tag the reader misses (no tag message), to exercise a tag
    /// count that does not match the detected vehicles.
    #[serde(default)]
    pub untagged_cars: Vec<usize>,
    /// The tags also carry each car's static wheel loads (`VehicleTag::wheel_loads_n`) with
    /// this relative error, as a weigh-in-motion scale or the consist's records would:
    /// each wheel's simulated load times `exp(e z)`, z standard normal drawn from the
    /// scenario's seed (0: the true loads). Absent: the tags carry no loads.
    #[serde(default)]
    pub tag_wheel_loads_rel_std: Option<f64>,
}

fn plus() -> i8 {
    1
}
fn one() -> f64 {
    1.0
}

/// `[[trains.loads]]`: one wheel's static load.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WheelLoad {
    /// Axle from the leading axle, 0-based.
    pub axle: u32,
    /// Side.
    pub side: Side,
    /// Static load, N (before `load_scale`).
    pub static_load_n: f64,
}

/// `[[trains.flats]]`: a flat on one wheel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlatEntry {
    /// Axle from the leading axle, 0-based.
    pub axle: u32,
    /// Side.
    pub side: Side,
    /// `new`, `rounded` or `intermediate`.
    pub shape: String,
    /// Blend for `intermediate`: 0 new .. 1 rounded.
    #[serde(default)]
    pub wear: Option<f64>,
    /// Length, mm.
    pub length_mm: f64,
    /// Depth, mm (absent for a new flat: from the chord).
    #[serde(default)]
    pub depth_mm: Option<f64>,
    /// Flat centre angle ahead of the contact when the wheel enters the zone, degrees.
    #[serde(default)]
    pub angle_deg: f64,
}

impl FlatEntry {
    /// As a [`FlatSpec`].
    pub fn to_spec(&self, key: &str) -> Result<FlatSpec, TwinError> {
        let shape = match self.shape.as_str() {
            "new" => FlatShape::New,
            "rounded" => FlatShape::Rounded,
            "intermediate" => FlatShape::Intermediate {
                wear: self.wear.unwrap_or(0.5),
            },
            other => {
                return Err(TwinError::InvalidParameter {
                    parameter: format!("{key}.shape"),
                    value: other.to_string(),
                    reason: "\"new\", \"rounded\" or \"intermediate\"".into(),
                })
            }
        };
        if matches!(shape, FlatShape::Rounded) && self.depth_mm.is_none() {
            return Err(TwinError::invalid(
                &format!("{key}.depth_mm"),
                f64::NAN,
                "a rounded flat needs a depth",
            ));
        }
        Ok(FlatSpec {
            shape,
            length_m: self.length_mm * 1e-3,
            depth_m: self.depth_mm.map(|d| d * 1e-3),
            angle_rad: self.angle_deg.to_radians(),
        })
    }
}

/// A simulated site recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimRecording {
    /// Time of the first sample, ns.
    pub t0_ns: i64,
    /// Sample rate, Hz.
    pub fs_hz: f64,
    /// Six channels in site channel order, m/s^2.
    pub channels: [Vec<f32>; N_CHANNELS],
    /// Ground truth, one entry per train.
    pub truth: Vec<PassageTruth>,
    /// Vehicle tags as a reader at the site origin gives them, in time order.
    #[serde(default)]
    pub vehicle_tags: Vec<VehicleTag>,
}

impl Scenario {
    /// Reads a scenario file (unknown keys rejected; the message names line and key).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, TwinError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| TwinError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut s: Scenario = toml::from_str(&text).map_err(|e| TwinError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        if s.site.is_relative() {
            s.site = path.parent().unwrap_or(Path::new(".")).join(&s.site);
        }
        Ok(s)
    }

    /// Loads the site the scenario names.
    pub fn load_site(&self) -> Result<Site, TwinError> {
        Ok(Site::from_file(&self.site)?)
    }
}

/// Axle offsets behind the leading axle, m, of a list of cars.
pub fn axle_offsets_m(cars: &[&CarType]) -> Vec<f64> {
    let mut out = Vec::new();
    let mut front = 0.0;
    for c in cars {
        let overhang = 0.5 * (c.length_m - c.bogie_centres_m);
        for bc in [overhang, overhang + c.bogie_centres_m] {
            out.push(front + bc - 0.5 * c.bogie_wheelbase_m);
            out.push(front + bc + 0.5 * c.bogie_wheelbase_m);
        }
        front += c.length_m;
    }
    let a0 = out.first().copied().unwrap_or(0.0);
    out.iter().map(|x| x - a0).collect()
}

struct Job {
    train: usize,
    axle: u32,
    run: WheelRun,
}

fn mix(a: u64, b: u64) -> u64 {
    // SplitMix64 step on a combination: decorrelated per-wheel seeds.
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Simulates a scenario on a site into one recording. `progress` is called with the fraction
/// of wheels done (from the calling thread only).
pub fn simulate(
    site: &Site,
    scenario: &Scenario,
    progress: &dyn Fn(f64),
) -> Result<SimRecording, TwinError> {
    check_header(scenario)?;
    let model = TwinModel::new(site, &scenario.options)?;
    let (jobs, mut truths) = plan(site, scenario)?;
    for j in &jobs {
        model.check_run(&j.run).map_err(|e| {
            prefix(
                e,
                &format!("trains[{}] axle {} {:?}", j.train, j.axle, j.run.side),
            )
        })?;
    }
    let vehicle_tags = vehicle_tags(scenario, &truths)?;
    let results: Vec<Mutex<Option<Result<WheelResult, TwinError>>>> =
        jobs.iter().map(|_| Mutex::new(None)).collect();
    let threads = scenario.options.threads.clamp(1, 16);
    // Wheels side by side (`TwinModel::run_wheels`), each result `run_wheel`'s bit for bit.
    let runs: Vec<WheelRun> = jobs.iter().map(|j| j.run.clone()).collect();
    let groups = TwinModel::lane_groups(&runs, threads);
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let n_jobs = jobs.len();
    // One group; false when none is left.
    let step = || {
        let g = next.fetch_add(1, Ordering::SeqCst);
        let Some(group) = groups.get(g) else {
            return false;
        };
        let refs: Vec<&WheelRun> = group.iter().map(|&i| &runs[i]).collect();
        for (&i, r) in group.iter().zip(model.run_wheels(&refs)) {
            if let Ok(mut slot) = results[i].lock() {
                *slot = Some(r);
            }
        }
        done.fetch_add(group.len(), Ordering::SeqCst);
        true
    };
    std::thread::scope(|sc| {
        for _ in 1..threads {
            sc.spawn(|| while step() {});
        }
        while step() {
            progress(done.load(Ordering::SeqCst) as f64 / n_jobs.max(1) as f64);
        }
    });
    progress(1.0);
    let mut wheel_results = Vec::with_capacity(n_jobs);
    for (i, slot) in results.into_iter().enumerate() {
        let r = slot
            .into_inner()
            .map_err(|_| TwinError::Numerical("worker thread panicked".into()))?
            .ok_or_else(|| TwinError::Numerical(format!("wheel job {i} not run")))?;
        let r = r.map_err(|e| {
            prefix(
                e,
                &format!(
                    "trains[{}] axle {} {:?}",
                    jobs[i].train, jobs[i].axle, jobs[i].run.side
                ),
            )
        })?;
        wheel_results.push(r);
    }

    // Superpose on the grid.
    let fs = site.fs_hz;
    let lead = (scenario.lead_in_s * fs).round() as i64;
    let tail = (scenario.tail_s * fs).round() as i64;
    let min_first = wheel_results
        .iter()
        .map(|r| r.first_sample)
        .min()
        .unwrap_or(0);
    if min_first < 0 {
        let t_need = -(min_first as f64) / fs;
        return Err(TwinError::invalid(
            "trains[0].t_origin_s",
            scenario.trains.first().map(|t| t.t_origin_s).unwrap_or(0.0),
            &format!(
                "the first wheel's signal starts {t_need:.3} s before t0_ns: start the train later"
            ),
        ));
    }
    let k_first = (min_first - lead).max(0);
    let k_last = wheel_results
        .iter()
        .map(|r| r.first_sample + r.contact_force_n.len() as i64)
        .max()
        .unwrap_or(0)
        + tail;
    let n_rec = (k_last - k_first).max(0) as usize;
    let mut channels: [Vec<f32>; N_CHANNELS] = Default::default();
    for c in channels.iter_mut() {
        *c = vec![0.0; n_rec];
    }
    for (j, r) in jobs.iter().zip(&wheel_results) {
        for (sig, &ch) in r.accel_mps2.iter().zip(&r.sensor_channels) {
            let off = (r.first_sample - k_first) as usize;
            for (k, &a) in sig.iter().enumerate() {
                channels[ch][off + k] += a;
            }
        }
        let tr = &mut truths[j.train];
        if let Some(w) = tr
            .wheels
            .iter_mut()
            .find(|w| w.axle_index == j.axle && w.side == j.run.side)
        {
            w.load_ratio = r.load_ratio;
            w.peak_contact_force_n = r.peak_contact_force_n;
            w.impacts = r.impacts.clone();
        }
    }
    // Sensor: noise, quantisation, saturation.
    let nz = &scenario.noise;
    let mut rng = ChaCha8Rng::seed_from_u64(mix(scenario.seed, 0x006e_6f69_7365));
    let normal = Normal::new(0.0, nz.accel_rms_mps2.max(0.0))
        .map_err(|e| TwinError::Numerical(e.to_string()))?;
    for (ch, sig) in channels.iter_mut().enumerate() {
        let range = site
            .sensors
            .iter()
            .find(|s| s.channel == ch)
            .map(|s| s.range_mps2)
            .unwrap_or(f64::INFINITY);
        let step = nz.adc_bits.map(|b| 2.0 * range / 2f64.powi(b as i32));
        for x in sig.iter_mut() {
            let mut y = *x as f64;
            if nz.accel_rms_mps2 > 0.0 {
                y += normal.sample(&mut rng);
            }
            if nz.saturate {
                y = y.clamp(-range, range);
            }
            if let Some(q) = step {
                y = (y / q).round() * q;
            }
            *x = y as f32;
        }
    }
    Ok(SimRecording {
        t0_ns: scenario.t0_ns + (k_first as f64 * 1e9 / fs).round() as i64,
        fs_hz: fs,
        channels,
        truth: truths,
        vehicle_tags,
    })
}

/// The tags of every train's cars: one per car not in `untagged_cars`, read when the car's
/// centre (the mean of its four axles) passes the site origin, with the car's orientation and
/// the train's direction. Deterministic: ids from the scenario, times from the consist.
fn vehicle_tags(
    scenario: &Scenario,
    truths: &[PassageTruth],
) -> Result<Vec<VehicleTag>, TwinError> {
    let mut tags = Vec::new();
    for (ti, (t, tr)) in scenario.trains.iter().zip(truths).enumerate() {
        let n_cars = t.cars.len();
        if !t.vehicle_ids.is_empty() && t.vehicle_ids.len() != n_cars {
            return Err(TwinError::invalid(
                &format!("trains[{ti}].vehicle_ids"),
                t.vehicle_ids.len() as f64,
                &format!("give one id per car ({n_cars} cars)"),
            ));
        }
        for (k, list) in [
            ("reversed_cars", &t.reversed_cars),
            ("untagged_cars", &t.untagged_cars),
        ] {
            if let Some(&c) = list.iter().find(|&&c| c >= n_cars) {
                return Err(TwinError::invalid(
                    &format!("trains[{ti}].{k}"),
                    c as f64,
                    &format!("train has {n_cars} cars"),
                ));
            }
        }
        for ci in 0..n_cars {
            if t.vehicle_ids.get(ci).is_some_and(|id| id.is_empty()) {
                return Err(TwinError::InvalidParameter {
                    parameter: format!("trains[{ti}].vehicle_ids[{ci}]"),
                    value: String::new(),
                    reason: "an id must not be empty".into(),
                });
            }
            if t.untagged_cars.contains(&ci) {
                continue;
            }
            let axles = &tr.axle_offsets_m[4 * ci..(4 * ci + 4).min(tr.axle_offsets_m.len())];
            let centre_m = axles.iter().sum::<f64>() / axles.len().max(1) as f64;
            tags.push(VehicleTag {
                time_ns: tr.t_axle0_at_origin_ns + (centre_m / tr.speed_mps * 1e9).round() as i64,
                vehicle_id: t
                    .vehicle_ids
                    .get(ci)
                    .cloned()
                    .unwrap_or_else(|| format!("t{ti}-c{ci}")),
                orientation: Some(if t.reversed_cars.contains(&ci) {
                    Orientation::Reversed
                } else {
                    Orientation::Forward
                }),
                direction: Some(t.direction),
                wheel_loads_n: match t.tag_wheel_loads_rel_std {
                    None => None,
                    Some(e) => Some(car_wheel_loads(scenario, ti, ci, tr, e)?),
                },
            });
        }
    }
    tags.sort_by_key(|t| t.time_ns);
    Ok(tags)
}

/// Car `ci`'s static wheel loads as its tag gives them (`VehicleTag::wheel_loads_n`): per
/// axle from the car's end 1, `[left, right]` in the car's frame (the rules of
/// `flatd_bus::identity`: a reversed car counts its axles from the trailing one, and its
/// sides swap when exactly one of "reversed" and "travelling against x" holds), each the
/// simulated load times `exp(rel_std z)`, z drawn from the scenario's seed, the train, the
/// car, the axle and the side.
fn car_wheel_loads(
    scenario: &Scenario,
    ti: usize,
    ci: usize,
    tr: &PassageTruth,
    rel_std: f64,
) -> Result<Vec<[f64; 2]>, TwinError> {
    if !(rel_std.is_finite() && (0.0..1.0).contains(&rel_std)) {
        return Err(TwinError::invalid(
            &format!("trains[{ti}].tag_wheel_loads_rel_std"),
            rel_std,
            "a relative error in [0, 1)",
        ));
    }
    let t = &scenario.trains[ti];
    let reversed = t.reversed_cars.contains(&ci);
    let swap = reversed != (t.direction == -1);
    let first = 4 * ci as u32;
    let n = (tr.axle_offsets_m.len() as u32)
        .saturating_sub(first)
        .min(4);
    let mut loads = vec![[0.0; 2]; n as usize];
    let mut rng = ChaCha8Rng::seed_from_u64(
        scenario
            .seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(((ti as u64) << 32) | ci as u64),
    );
    for w in tr
        .wheels
        .iter()
        .filter(|w| (first..first + n).contains(&w.axle_index))
    {
        let a = if reversed {
            first + n - 1 - w.axle_index
        } else {
            w.axle_index - first
        };
        let side = usize::from((w.side == Side::Right) != swap);
        let z: f64 = rand_distr::StandardNormal.sample(&mut rng);
        loads[a as usize][side] = w.static_load_n * (rel_std * z).exp();
    }
    Ok(loads)
}

/// Checks a scenario against its site without simulating: returns the number of wheel runs.
pub fn check(site: &Site, scenario: &Scenario) -> Result<usize, TwinError> {
    check_header(scenario)?;
    let model = TwinModel::new(site, &scenario.options)?;
    let (jobs, _) = plan(site, scenario)?;
    for j in &jobs {
        model.check_run(&j.run).map_err(|e| {
            prefix(
                e,
                &format!("trains[{}] axle {} {:?}", j.train, j.axle, j.run.side),
            )
        })?;
    }
    Ok(jobs.len())
}

fn check_header(scenario: &Scenario) -> Result<(), TwinError> {
    if !scenario.hidden.effects.is_empty() {
        return Err(TwinError::invalid(
            "hidden.effects",
            scenario.hidden.effects.len() as f64,
            "no hidden effects are implemented yet",
        ));
    }
    for (k, x) in [
        ("lead_in_s", scenario.lead_in_s),
        ("tail_s", scenario.tail_s),
    ] {
        if !(x.is_finite() && (0.0..=60.0).contains(&x)) {
            return Err(TwinError::invalid(k, x, "allowed 0 to 60 s"));
        }
    }
    let nz = &scenario.noise;
    if !(nz.accel_rms_mps2.is_finite() && nz.accel_rms_mps2 >= 0.0) {
        return Err(TwinError::invalid(
            "noise.accel_rms_mps2",
            nz.accel_rms_mps2,
            "must be 0 or more",
        ));
    }
    if let Some(b) = nz.adc_bits {
        if !(4..=32).contains(&b) {
            return Err(TwinError::invalid(
                "noise.adc_bits",
                b as f64,
                "allowed 4 to 32",
            ));
        }
    }
    Ok(())
}

fn plan(site: &Site, scenario: &Scenario) -> Result<(Vec<Job>, Vec<PassageTruth>), TwinError> {
    let mut jobs = Vec::new();
    let mut truths = Vec::new();
    for (ti, t) in scenario.trains.iter().enumerate() {
        let key = format!("trains[{ti}]");
        let v = match (t.speed_mps, t.speed_kmh) {
            (Some(v), None) => v,
            (None, Some(k)) => k / 3.6,
            _ => {
                return Err(TwinError::invalid(
                    &format!("{key}.speed_kmh"),
                    f64::NAN,
                    "give exactly one of speed_kmh, speed_mps",
                ))
            }
        };
        if !(v.is_finite() && v > 0.0) {
            return Err(TwinError::invalid(
                &format!("{key}.speed"),
                v,
                "must be above 0",
            ));
        }
        if !t.t_origin_s.is_finite() {
            return Err(TwinError::invalid(
                &format!("{key}.t_origin_s"),
                t.t_origin_s,
                "must be finite",
            ));
        }
        if !(t.load_scale.is_finite() && t.load_scale > 0.0) {
            return Err(TwinError::invalid(
                &format!("{key}.load_scale"),
                t.load_scale,
                "must be above 0",
            ));
        }
        if t.cars.is_empty() {
            return Err(TwinError::invalid(
                &format!("{key}.cars"),
                0.0,
                "at least one car",
            ));
        }
        let mut cars = Vec::new();
        for (ci, name) in t.cars.iter().enumerate() {
            let c = scenario
                .vehicles
                .get(name)
                .ok_or_else(|| TwinError::InvalidParameter {
                    parameter: format!("{key}.cars[{ci}]"),
                    value: name.clone(),
                    reason: "no such entry in [vehicles]".into(),
                })?;
            if !(c.length_m > c.bogie_centres_m + c.bogie_wheelbase_m
                && c.bogie_centres_m > c.bogie_wheelbase_m
                && c.bogie_wheelbase_m > 0.5)
            {
                return Err(TwinError::invalid(
                    &format!("vehicles.{name}.length_m"),
                    c.length_m,
                    "need length > bogie_centres + wheelbase, bogie_centres > wheelbase > 0.5 m",
                ));
            }
            cars.push(c);
        }
        let offsets = axle_offsets_m(&cars);
        let n_axles = offsets.len() as u32;
        let mut wheels = Vec::new();
        for (ai, &off) in offsets.iter().enumerate() {
            let car = cars[ai / 4];
            for side in [Side::Left, Side::Right] {
                let mut load = car.wheel_load_n.unwrap_or(site.vehicle.static_load_n);
                if let Some(l) = t
                    .loads
                    .iter()
                    .find(|l| l.axle as usize == ai && l.side == side)
                {
                    load = l.static_load_n;
                }
                load *= t.load_scale;
                let mut flat = None;
                for (fi, f) in t.flats.iter().enumerate() {
                    if f.axle >= n_axles {
                        return Err(TwinError::invalid(
                            &format!("{key}.flats[{fi}].axle"),
                            f.axle as f64,
                            &format!("train has {n_axles} axles"),
                        ));
                    }
                    if f.axle as usize == ai && f.side == side {
                        flat = Some(f.to_spec(&format!("{key}.flats[{fi}]"))?);
                    }
                }
                let wheel_seed = mix(
                    scenario.seed,
                    ((ti as u64) << 32) | ((ai as u64) << 1) | side.index() as u64,
                );
                let roughness = scenario.roughness.as_ref().map(|r| RoughnessSpec {
                    offset_db: r.offset_db,
                    min_wavelength_m: r.min_wavelength_m,
                    max_wavelength_m: r.max_wavelength_m,
                    seed: wheel_seed,
                    ..Default::default()
                });
                let t_origin_ns = scenario.t0_ns + ((t.t_origin_s + off / v) * 1e9).round() as i64;
                let run = WheelRun {
                    side,
                    direction: t.direction,
                    speed_mps: v,
                    static_load_n: load,
                    unsprung_mass_kg: car
                        .unsprung_mass_kg
                        .unwrap_or(site.vehicle.unsprung_mass_kg),
                    wheel_radius_m: site.vehicle.wheel_radius_m,
                    hertz_constant_n_per_m1p5: site.vehicle.hertz_constant_n_per_m1p5,
                    flat,
                    t_at_origin_ns: t_origin_ns,
                    grid_t0_ns: scenario.t0_ns,
                    roughness,
                };
                wheels.push(WheelTruth {
                    axle_index: ai as u32,
                    side,
                    static_load_n: load,
                    flat,
                    load_ratio: f64::NAN,
                    peak_contact_force_n: f64::NAN,
                    impacts: Vec::new(),
                });
                jobs.push(Job {
                    train: ti,
                    axle: ai as u32,
                    run,
                });
            }
        }
        truths.push(PassageTruth {
            train_index: ti as u32,
            direction: t.direction,
            speed_mps: v,
            t_axle0_at_origin_ns: scenario.t0_ns + (t.t_origin_s * 1e9).round() as i64,
            axle_offsets_m: offsets,
            wheels,
        });
    }
    // Validate every run before simulating any.
    for j in &jobs {
        if let Some(rs) = &j.run.roughness {
            crate::wheel::Roughness::new(rs).map_err(|e| prefix(e, "roughness"))?;
        }
        if let Some(f) = &j.run.flat {
            crate::wheel::FlatProfile::new(f, j.run.wheel_radius_m).map_err(|e| {
                prefix(
                    e,
                    &format!("trains[{}] axle {} {:?}", j.train, j.axle, j.run.side),
                )
            })?;
        }
    }

    Ok((jobs, truths))
}

fn prefix(e: TwinError, at: &str) -> TwinError {
    match e {
        TwinError::InvalidParameter {
            parameter,
            value,
            reason,
        } => TwinError::InvalidParameter {
            parameter: format!("{at}: {parameter}"),
            value,
            reason,
        },
        other => other,
    }
}

#[cfg(test)]
mod tag_tests {
    use super::*;

    fn train(cars: usize, extra: &str) -> TrainSpec {
        let names: Vec<String> = (0..cars).map(|_| "\"m\"".to_string()).collect();
        toml::from_str(&format!(
            "t_origin_s = 1.0\nspeed_mps = 20.0\ncars = [{}]\n{extra}",
            names.join(",")
        ))
        .unwrap()
    }

    fn truth(ti: u32, t0_ns: i64, cars: usize) -> PassageTruth {
        let car = CarType {
            length_m: 19.0,
            bogie_centres_m: 12.6,
            bogie_wheelbase_m: 2.2,
            wheel_load_n: None,
            unsprung_mass_kg: None,
        };
        let cs: Vec<&CarType> = (0..cars).map(|_| &car).collect();
        PassageTruth {
            train_index: ti,
            direction: 1,
            speed_mps: 20.0,
            t_axle0_at_origin_ns: t0_ns,
            axle_offsets_m: axle_offsets_m(&cs),
            wheels: vec![],
        }
    }

    fn scenario(trains: Vec<TrainSpec>) -> Scenario {
        let mut s: Scenario = toml::from_str("site = \"x.toml\"\ntrains = []").unwrap();
        s.trains = trains;
        s
    }

    #[test]
    fn one_tag_per_car_at_its_centre_with_ids_orientation_and_misses() {
        let sc = scenario(vec![
            train(2, ""),
            train(
                3,
                "vehicle_ids = [\"A\", \"B\", \"C\"]\nreversed_cars = [1]\nuntagged_cars = [2]",
            ),
        ]);
        let truths = [truth(0, 1_000_000_000, 2), truth(1, 20_000_000_000, 3)];
        let tags = vehicle_tags(&sc, &truths).unwrap();
        let ids: Vec<&str> = tags.iter().map(|t| t.vehicle_id.as_str()).collect();
        assert_eq!(ids, ["t0-c0", "t0-c1", "A", "B"]);
        // Car 0's centre is half the bogie-centre distance behind the leading bogie centre:
        // axles at 0, 2.2, 12.6, 14.8 m -> centre 7.4 m -> 0.37 s at 20 m/s.
        assert_eq!(tags[0].time_ns, 1_000_000_000 + 370_000_000);
        // The next car's centre is one car length (19 m, 0.95 s) further.
        assert_eq!(tags[1].time_ns - tags[0].time_ns, 950_000_000);
        assert_eq!(tags[3].orientation, Some(Orientation::Reversed));
        assert_eq!(tags[2].orientation, Some(Orientation::Forward));
        assert_eq!(tags[2].direction, Some(1));
        assert_eq!(vehicle_tags(&sc, &truths).unwrap(), tags, "deterministic");

        let bad = scenario(vec![train(2, "vehicle_ids = [\"A\"]")]);
        let e = vehicle_tags(&bad, &truths[..1]).unwrap_err().to_string();
        assert!(e.contains("trains[0].vehicle_ids"), "{e}");
        let bad = scenario(vec![train(2, "reversed_cars = [5]")]);
        let e = vehicle_tags(&bad, &truths[..1]).unwrap_err().to_string();
        assert!(e.contains("reversed_cars"), "{e}");
    }
}
