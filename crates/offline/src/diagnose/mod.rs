//! Model discrepancy (`flatd diagnose`): re-simulate the measured passages with the site's
//! nominal twin, compare on roughness-robust quantities (band spectra, pinned–pinned centroid,
//! quasi-static bands and the amplitude-normalised quasi-static shape per channel; on the DSP
//! path with each candidate twin's loads, flats, speed and timing re-calibrated to it), fit
//! every candidate cause of the catalogue on half of the passages, score it on the other half
//! with a penalty per parameter, and name the cause only when it is significant against the
//! passages' own scatter. See `docs/discrepancy.md`.

pub mod conditions;
pub mod effects;
pub mod features;
pub mod generate;
pub mod passages;
pub mod product;

use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex};

use flatd_twin::{MovingLoad, TwinError, TwinModel, TwinOptions};
use flatd_types::{PassageTruth, Site, TrackParams, N_CHANNELS};
use serde::{Deserialize, Serialize};

pub use conditions::{estimate_conditions, ConditionsReport, ConditionsSource, WheelConditions};
pub use effects::{Effect, Sos, CATALOGUE};
pub use generate::{finish, generate, generate_mechanical, random_effect, GenOptions, Mechanical};
pub use product::{product_gain, FlatEstimate, ProductGain, ProductOptions};

use features::FeaturePlan;
use passages::Window;

/// Errors of the diagnosis; each names the input, parameter or passage that was wrong.
#[derive(Debug, thiserror::Error)]
pub enum DiagnoseError {
    /// The twin failed or rejected a parameter.
    #[error("twin: {0}")]
    Twin(#[from] TwinError),
    /// The measured data cannot be used.
    #[error("measured data: {0}")]
    Input(String),
    /// The operational DSP could not be planned for the site.
    #[error("dsp: {0}")]
    Dsp(#[from] flatd_dsp::DspError),
    /// A parameter value is out of range.
    #[error("`{parameter}` = {value}: {reason}")]
    Parameter {
        /// Parameter name.
        parameter: String,
        /// Value.
        value: f64,
        /// What is allowed.
        reason: String,
    },
}

/// A measured recording as the diagnosis sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Measured {
    /// Sample rate, Hz (must equal the site's).
    pub fs_hz: f64,
    /// Time of sample 0, ns.
    pub t0_ns: i64,
    /// Six channels, m/s^2, indexed by channel.
    pub channels: [Vec<f32>; N_CHANNELS],
    /// The wheels' truth per passage (speed, axle timing, static loads, flats), when the
    /// recording carries it. Required by this version (see `docs/discrepancy.md`).
    pub truth: Option<Vec<PassageTruth>>,
}

/// Settings of the diagnosis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiagnoseOptions {
    /// Twin numerics of the re-simulations.
    pub twin: TwinOptions,
    /// Sensor noise added to the simulations, RMS m/s^2.
    pub noise_rms_mps2: f64,
    /// Seed of the simulations' roughness and noise.
    pub seed: u64,
    /// Worker threads.
    pub threads: usize,
    /// Smallest number of usable passages (half fit, half held out).
    pub min_passages: usize,
    /// Held-out chi-square improvement (beyond the parameter penalty) a cause must reach to be
    /// named.
    pub significance: f64,
    /// Track candidates (one per group: the best bay, the best sleeper) refined and scored on
    /// the held-out passages: the ones with the lowest fitted discrepancy after the bracketing
    /// simulations. The others are reported unscored (`score` null).
    #[serde(default = "default_track_finalists")]
    pub track_finalists: usize,
    /// Where the passages' operating conditions come from: None (default) takes the truth
    /// topic when the recording has one and the operational DSP otherwise.
    #[serde(default)]
    pub conditions: Option<ConditionsSource>,
    /// DSP path: calibrate each track candidate's speed against the DSP's speed on its own
    /// simulation (the DSP's speed is biased on a voided sleeper; `docs/discrepancy.md`,
    /// per-candidate calibration). On by default since 2026-12-23 (with
    /// `speed_calibration_exact`); about +80 wheel runs a diagnosis for the derivatives.
    #[serde(default = "passages::default_true")]
    pub speed_calibration: bool,
    /// With `speed_calibration`: re-simulate each candidate passage whose speed correction
    /// exceeds [`EXACT_DLN_V`] at its corrected speed (axle timing at the sensors' mean kept,
    /// the quasi-static shape read at the conditions) instead of correcting its features to
    /// second order with the nominal twin's speed derivatives, which leave out how the
    /// candidate's own features move with the speed. Costs a second simulation of those
    /// passages (the voided sleepers, mostly: about +200 wheel runs on the test site). On by
    /// default; off, the second-order correction fits the sleeper-4 draw of the randomised
    /// test at x0.321 for x0.128 (`docs/discrepancy.md`).
    #[serde(default = "passages::default_true")]
    pub speed_calibration_exact: bool,
    /// DSP path: fit each flat to the strike's low-band RMS (250-800 Hz) as well as its peak
    /// and RMS (mean of the three ln ratios), so the fitted flat also reproduces the rail-on-pad
    /// range of the measured strike. Off by default: it brings the 40-passage bay-spacing case
    /// from a gain of 0.45 to 0.84, but the null case then names a bay-3 spacing of 0.603 m and
    /// the voided-sleeper cases miss (sleeper 2 fitted x0.42 for x0.1); open, see
    /// `docs/discrepancy.md`.
    #[serde(default)]
    pub flat_fit_low_band: bool,
    /// Fade of each re-simulated wheel run's sensor signals at its ends, m of travel (0: cut
    /// off; default [`passages::RUN_FADE_M`]; see [`passages::superpose`]). A run cut off
    /// abruptly puts a random transient into the quasi-static shape of the sensor where the
    /// other axle's run ends (sensor 3 of the test site): the DSP-path null case's shape
    /// disagreement at bay 3 (share 0.212 -> 0.068 faded). The default since 2026-12-23, with
    /// the spread moving load and the short roughness (`docs/discrepancy.md`). A generated
    /// recording must use the same value (`GenOptions::run_fade_m`).
    #[serde(default = "passages::default_run_fade_m")]
    pub run_fade_m: f64,
    /// Shortest roughness wavelength of the re-simulations, m (default
    /// [`passages::ROUGHNESS_MIN_WAVELENGTH_M`], 3.15 mm; the twin's own 0.01 m leaves a
    /// wheel's rail nothing to excite above speed / 1 cm). A generated recording must use the
    /// same value (`GenOptions::roughness_min_wavelength_m`).
    #[serde(default = "passages::default_roughness_min_wavelength_m")]
    pub roughness_min_wavelength_m: f64,
    /// The roughness' contact filter at each component's own wavenumber (default `true`; see
    /// `flatd_twin::RoughnessSpec::contact_filter_per_component`): at the band centres its zeros
    /// empty the 4 mm band, a gap in the rail's spectrum near speed / 4 mm that moves with the
    /// speed, so a DSP speed error of a few percent moved whole 1/6-octave bands
    /// (`docs/discrepancy.md`, session 20). A generated recording must use the same value
    /// (`GenOptions::roughness_filter_per_component`).
    #[serde(default = "passages::default_true")]
    pub roughness_filter_per_component: bool,
}

fn default_track_finalists() -> usize {
    2
}

/// One re-simulated passage: PSD per channel (with the quasi-static bands and shape
/// appended), the twin's load ratio per wheel of the truth (NaN for a wheel that was not
/// simulated) and, on the DSP path, what the operational DSP reports of the simulated passage
/// (for the per-candidate load and speed calibration).
#[derive(Debug, Clone, PartialEq)]
struct PassageSim {
    psd: Vec<Vec<f64>>,
    load_ratios: Vec<f64>,
    dsp: Option<DspView>,
    /// DSP path, candidate twin: the correction in ln(speed) that its features still need
    /// (applied to second order in [`Ctx::track_feats`] through [`Recal::jac_v`]; see
    /// [`SpeedRef`]). 0 for the nominal twin.
    ln_speed: f64,
    /// Per wheel of the truth with a flat: the strike the sensors see best (position, peak
    /// and RMS of the wheel's own rail response around it), for the per-candidate flat
    /// calibration.
    impacts: Vec<Option<Strike>>,
}

/// A flat wheel's strike: position (m) and the peak and RMS of its rail response around it.
type Strike = (f64, [f64; 2]);

/// What the operational DSP reports of one simulated passage: per axle its quasi-static peak
/// per rail and its speed.
#[derive(Debug, Clone, PartialEq)]
struct DspView {
    qs: Vec<[f64; 2]>,
    speed_mps: Vec<f64>,
}

impl DspView {
    fn new(axles: &[flatd_dsp::AxleTrack]) -> Self {
        Self {
            qs: axles.iter().map(|a| a.quasi_static_mps2).collect(),
            speed_mps: axles.iter().map(|a| a.speed_mps).collect(),
        }
    }

    /// ln of the mean axle speed (the conditions' speed is that mean).
    fn ln_speed(&self) -> f64 {
        (self.speed_mps.iter().sum::<f64>() / self.speed_mps.len().max(1) as f64).ln()
    }
}

/// The per-candidate speed calibration of the DSP path, per passage: the DSP's view of the
/// nominal twin's simulation of the passage at the conditions, and how its speed moves when
/// the simulated speed moves (from the nominal simulations at speed x e^(+-[`RECAL_DLN_V`]) of
/// [`Recal::jac_v`]). The conditions' speed is the DSP's estimate on the measured passage; a
/// candidate twin on which the DSP estimates differently (a voided sleeper pulls the
/// neighbouring sensors' quasi-static peaks towards it, which the DSP's speed fit reads as a
/// faster or slower train) must be simulated at the speed at which the DSP's estimate on it
/// equals the measured one, i.e. (the DSP's bias being the same at the neighbouring speeds)
/// the conditions' speed minus the candidate's bias over the nominal's: ln v = ln v_c -
/// (ln V_cand - ln V_nom) / (d ln V / d ln v). The nominal twin is its own calibration (its
/// own small bias stays in the conditions, as for the loads). On by default
/// ([`DiagnoseOptions::speed_calibration`]; large corrections by re-simulation,
/// [`DiagnoseOptions::speed_calibration_exact`]).
#[derive(Debug, Clone)]
struct SpeedRef {
    nominal: DspView,
    /// d ln V_dsp / d ln v (about 1).
    dv: f64,
}

impl SpeedRef {
    /// The candidate's correction d ln v; None when the DSP found another number of axles.
    fn correction(&self, cand: &DspView) -> Option<f64> {
        let n = self.nominal.speed_mps.len();
        if cand.speed_mps.len() != n || n == 0 {
            return None;
        }
        let dlv = ((self.nominal.ln_speed() - cand.ln_speed()) / self.dv).clamp(-0.25, 0.25);
        dlv.is_finite().then_some(dlv)
    }
}

/// A speed correction above which `DiagnoseOptions::speed_calibration_exact` re-simulates.
pub const EXACT_DLN_V: f64 = 0.02;

/// Passage `p` at speed x `q` with each axle's time at the sensors' mean position `x_mid`
/// kept (the pivot of the DSP's speed fit): the axles' time differences kept, so the offsets
/// scale with the speed.
fn at_speed(p: &mut PassageTruth, q: f64, x_mid: f64) {
    let v = p.speed_mps;
    let dt = f64::from(p.direction) * x_mid * (1.0 / v - 1.0 / (v * q));
    p.t_axle0_at_origin_ns += (dt * 1e9).round() as i64;
    p.speed_mps = v * q;
    for o in p.axle_offsets_m.iter_mut() {
        *o *= q;
    }
}

/// The per-candidate load calibration of the DSP path. The conditions' static loads are the
/// measured quasi-static peaks over the nominal twin's (`conditions.rs`), so they hold for the
/// nominal twin only: a candidate twin with another track stiffness gives the same wheel
/// another quasi-static peak. For a candidate, each wheel's load is re-calibrated by the
/// ratio of the DSP's quasi-static peak on the nominal twin's simulation of the passage to
/// that on the candidate twin's (both at the conditions' loads, same roughness and noise:
/// common random numbers), i.e. measured peak / candidate peak at the nominal load, the
/// response being linear in the load. The candidate's features at the re-calibrated loads are
/// its features at the conditions' loads plus ln(ratio) times their derivative in ln(load),
/// taken once per passage from the nominal twin (one extra simulation of every passage at
/// loads x e^0.1): first order in a ratio of at most ~15 %, and the quasi-static shape
/// features, being amplitude-normalised, hardly depend on it.
/// The speed is calibrated the same way (see [`SpeedRef`]), to second order through `jac_v`
/// (two more nominal simulations of every passage, at speed x e^(+-0.1)), and the loads then
/// follow the speed (the DSP's quasi-static peak goes about as v^2: `qs_dv`).
#[derive(Debug, Clone)]
struct Recal {
    /// d feature / d ln(load), `[passage][feature]` (nominal twin).
    jac: Vec<Vec<f64>>,
    /// The DSP's quasi-static peaks on the nominal twin's simulation, per passage.
    qs_nom: Vec<Option<Vec<[f64; 2]>>>,
    /// The features' change with ln(speed) at the axles' times at the sensors' mean position
    /// kept and the flats re-calibrated to the same strikes, to second order (central
    /// differences): `[passage][feature]` = [d f / d ln v, (d^2 f / d ln v^2) / 2] (nominal
    /// twin).
    jac_v: Vec<Vec<[f64; 2]>>,
    /// The same for ln(DSP quasi-static peak) per passage and rail (nominal twin; the first
    /// about 2).
    qs_dv: Vec<[Option<[f64; 2]>; 2]>,
}

/// Step in ln(load) of the derivative of [`Recal::jac`].
const RECAL_DLN: f64 = 0.1;

/// Step in ln(speed) of the central differences of [`Recal::jac_v`] (the candidates'
/// corrections reach about +-0.15: a voided sleeper on either side of a sensor bay).
const RECAL_DLN_V: f64 = 0.1;

/// Simulated PSDs of single passages, shared between diagnoses (and within one): keyed by
/// everything a re-simulation depends on (the candidate site's physics, the passage, its
/// window, the seed, the twin numerics and the noise), so a hit is the same computation.
/// Safe to share between threads: a passage being simulated by one diagnosis is waited for,
/// not simulated twice.
#[derive(Debug, Default)]
pub struct SimCache {
    map: Mutex<HashMap<String, Option<Arc<PassageSim>>>>,
    ready: Condvar,
}

impl SimCache {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of passages held.
    pub fn len(&self) -> usize {
        self.map
            .lock()
            .map(|m| m.values().filter(|v| v.is_some()).count())
            .unwrap_or(0)
    }

    /// True when nothing is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The fast twin numerics the diagnosis and the generator use by default: time step half a
/// 25.6 kHz sample (validated set: a quarter), two bays of run-in and four of free rail
/// (validated set: four and six), elements of at most 0.039 m (validated: 0.04) so that a
/// 0.6 m bay is not a special case whose uniform 0.04 m mesh responds 1.5-2 dB differently
/// above 2 kHz from a slightly longer or shorter bay (the element-passing harmonics of the
/// patch load, most likely: found 2026-12-23, not re-checked with the spread load). The moving
/// load is the Hann-spread one (`MovingLoad::Spread`, 10 mm; validated set: the 6 mm patch):
/// the patch's harmonics at k v / element length put 3-10 kHz content into every generated
/// and simulated passage that grows as load^1.3, so the DSP's 6-8 % load errors made the high
/// bands disagree (`docs/discrepancy.md`, session 19). Both sides of a comparison must use the
/// same numerics.
pub fn fast_twin_options() -> TwinOptions {
    TwinOptions {
        dt_s: 1.0 / (2.0 * 25_600.0),
        element_length_m: 0.039,
        bays_before_after: 2,
        margin_bays: 4,
        moving_load: MovingLoad::Spread {
            half_length_m: 0.01,
        },
        ..Default::default()
    }
}

impl Default for DiagnoseOptions {
    fn default() -> Self {
        Self {
            twin: fast_twin_options(),
            noise_rms_mps2: 0.3,
            seed: 0x5eed,
            threads: 2,
            min_passages: 4,
            significance: 20.0,
            track_finalists: default_track_finalists(),
            conditions: None,
            speed_calibration: true,
            speed_calibration_exact: true,
            flat_fit_low_band: false,
            run_fade_m: passages::RUN_FADE_M,
            roughness_min_wavelength_m: passages::ROUGHNESS_MIN_WAVELENGTH_M,
            roughness_filter_per_component: true,
        }
    }
}

/// One candidate's fit and score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateScore {
    /// Catalogue id.
    pub cause: String,
    /// Fitted parameters.
    pub parameters: serde_json::Value,
    /// Held-out score: chi-square of the held-out passages plus `n_params * ln(n_features)`
    /// (lower is better; the nominal model's is `nominal_score`). NaN (JSON null) for a track
    /// candidate that was not among the finalists on the fitting passages.
    #[serde(deserialize_with = "f64_or_null")]
    pub score: f64,
    /// Discrepancy on the fitting passages at the fitted parameters.
    pub discrepancy_fit: f64,
    /// Discrepancy on the held-out passages (NaN, JSON null, when not scored).
    #[serde(deserialize_with = "f64_or_null")]
    pub discrepancy_held_out: f64,
    /// The fitted effect.
    pub effect: Effect,
}

/// Reads a number or `null` (serde_json writes NaN as null) as f64.
fn f64_or_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The extended site/track model: what the twin should be built from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExtendedModel {
    /// The effect added to the nominal site (None: nominal).
    pub effect: Option<Effect>,
    /// Track parameters of the extended model (write as a track file).
    pub track: TrackParams,
    /// Bays of the extended model, m (the site's `[track] bays_m`).
    pub bays_m: Vec<f64>,
    /// Filter on each channel's simulated signal (None: none).
    pub channel_filters: Vec<Option<Sos>>,
}

impl ExtendedModel {
    /// The extended model of `site` with `effect`.
    pub fn new(site: &Site, effect: Option<Effect>) -> Self {
        let s = effect
            .map(|e| e.apply_site(site))
            .unwrap_or_else(|| site.clone());
        Self {
            effect,
            track: s.track.clone(),
            bays_m: s.bays_m.clone(),
            channel_filters: (0..N_CHANNELS)
                .map(|c| effect.and_then(|e| e.channel_filter(c, site.fs_hz)))
                .collect(),
        }
    }

    /// The site to build the twin from.
    pub fn site(&self, nominal: &Site) -> Site {
        let mut s = nominal.clone();
        s.track = self.track.clone();
        s.bays_m = self.bays_m.clone();
        s
    }
}

/// A feature that disagrees, for the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Deviation {
    /// Channel.
    pub channel: usize,
    /// `band <lo>-<hi> Hz`, `pinned-pinned centroid`, `quasi-static band <lo>-<hi> Hz` or
    /// `quasi-static shape at +-<d> m`.
    pub feature: String,
    /// Mean measured minus nominal simulated (dB, 1/10 octave for the centroid, % of the
    /// peak for the shape).
    pub difference: f64,
    /// The same in units of its standard error (held-out passages).
    pub z_before: f64,
    /// After the extension.
    pub z_after: f64,
}

/// One group's share of the mean square z (see [`Diagnosis::share_by_feature`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiscrepancyShare {
    /// `channel <c>`, `bands <lo>-<hi> Hz`, `pinned-pinned centroid`, `quasi-static bands`
    /// or `quasi-static shape`.
    pub group: String,
    /// Number of features in the group.
    pub n_features: usize,
    /// Share of the nominal twin's mean square z.
    pub before: f64,
    /// Share of the extended twin's.
    pub after: f64,
}

/// One compared feature per held-out passage, measured / nominal / extended (for the report's
/// plot of the quantity that disagrees most).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureSeries {
    /// Channel.
    pub channel: usize,
    /// Feature name as in [`Deviation::feature`].
    pub feature: String,
    /// Unit of the values (`dB`, `1/10 octave` or `% of peak`).
    pub unit: String,
    /// Index of each held-out passage in the diagnosis' passages.
    pub passage: Vec<usize>,
    /// Measured values.
    pub measured: Vec<f64>,
    /// Nominal twin.
    pub nominal: Vec<f64>,
    /// Extended twin.
    pub extended: Vec<f64>,
    /// z of the mean difference, nominal.
    pub z_before: f64,
    /// z after the extension.
    pub z_after: f64,
}

/// Mean band levels of one channel for the report's plots (held-out passages).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelSpectra {
    /// Channel.
    pub channel: usize,
    /// Band centres, Hz.
    pub band_hz: Vec<f64>,
    /// Measured, dB.
    pub measured_db: Vec<f64>,
    /// Nominal twin, dB.
    pub nominal_db: Vec<f64>,
    /// Extended twin, dB.
    pub extended_db: Vec<f64>,
}

/// The twin's load ratio for the measured flats against their truth, nominal and extended
/// twin: each flat wheel of the held-out passages re-simulated with its speed, load and flat
/// (and the diagnosis' roughness draw). A product-level proxy: correction functions derived
/// from a twin inherit its load-ratio bias. Only when the truth carries load ratios.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoadRatioCheck {
    /// Flat wheels compared.
    pub n_wheels: usize,
    /// Mean |twin - truth| / truth, nominal twin.
    pub rel_error_nominal: f64,
    /// The same, extended twin.
    pub rel_error_extended: f64,
    /// Mean (twin - truth) / truth, nominal twin.
    pub bias_nominal: f64,
    /// The same, extended twin.
    pub bias_extended: f64,
}

/// The result of a diagnosis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnosis {
    /// Catalogue id of the named cause, or `"none"`.
    pub cause: String,
    /// Its fitted parameters (null for none).
    pub parameters: serde_json::Value,
    /// Discrepancy of the nominal twin on the held-out passages beyond what the passages' own
    /// scatter explains: `max(mean_square_z_before - 1, 0)` (0: the scatter explains it all).
    pub discrepancy_before: f64,
    /// The same for the extended twin.
    pub discrepancy_after: f64,
    /// `1 - after / before` (0 when there is nothing to explain).
    pub gain: f64,
    /// Mean square z over the features, nominal twin, held out (about 1 when the model
    /// explains the data within the scatter).
    pub mean_square_z_before: f64,
    /// The same for the extended twin.
    pub mean_square_z_after: f64,
    /// `1 - mean_square_z_after / mean_square_z_before` (the raw ratio, for comparison).
    pub gain_mean_square: f64,
    /// Held-out score of the nominal model (chi-square, no parameters).
    pub nominal_score: f64,
    /// Every candidate, best first.
    pub candidates: Vec<CandidateScore>,
    /// The extended model.
    pub extended_model: ExtendedModel,
    /// Passages used for fitting and held out.
    pub passages_fit: usize,
    /// Held-out passages.
    pub passages_held_out: usize,
    /// Number of compared features.
    pub n_features: usize,
    /// The most deviating features of the nominal model.
    pub worst: Vec<Deviation>,
    /// Mean band levels per channel, measured / nominal / extended (held out).
    pub spectra: Vec<ChannelSpectra>,
    /// The feature that disagrees most with the nominal model, per held-out passage.
    #[serde(default)]
    pub worst_series: Option<FeatureSeries>,
    /// Twin wheel runs made by this diagnosis (passages found in a shared [`SimCache`] not
    /// counted).
    pub wheel_runs: usize,
    /// The twin's load ratio of the measured flats against their truth, before and after.
    pub twin_load_ratio: Option<LoadRatioCheck>,
    /// Where the operating conditions came from and, for the DSP path, how they compare with
    /// the truth when the recording carries it.
    #[serde(default)]
    pub conditions: Option<ConditionsReport>,
    /// The product-level gain (correction tables re-derived with the extended twin, the
    /// load-ratio estimates of the measured flats before and after), when asked for
    /// ([`product_gain`]; CLI `--product`).
    #[serde(default)]
    pub product_gain: Option<ProductGain>,
    /// The features the extended model still disagrees on most (largest |z_after|, held out):
    /// what is left to explain.
    #[serde(default)]
    pub worst_after: Vec<Deviation>,
    /// The mean square z (before and after) split by kind of feature: each group's share,
    /// `sum z^2 / n_features` over its features, so that the groups add up to
    /// `mean_square_z_before` and `mean_square_z_after`.
    #[serde(default)]
    pub share_by_feature: Vec<DiscrepancyShare>,
    /// The same split by channel.
    #[serde(default)]
    pub share_by_channel: Vec<DiscrepancyShare>,
    /// DSP path, track cause named: the extended twin's static loads over the conditions'
    /// (the nominal twin's), geometric mean over the held-out wheels, from the per-candidate
    /// load calibration (e.g. above 1 for a stiffer track, whose smaller quasi-static peaks
    /// the nominal calibration reads as lighter wheels). None otherwise.
    #[serde(default)]
    pub load_factor_extended: Option<f64>,
}

/// Bays that hold a sensor.
pub fn sensor_bays(site: &Site) -> Vec<usize> {
    let x = site.sleeper_positions_m();
    let mut v: Vec<usize> = site
        .sensors
        .iter()
        .filter_map(|s| {
            x.windows(2)
                .position(|w| s.position_m >= w[0] && s.position_m < w[1])
        })
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// PSDs of one set of passages: `[passage][channel][bin]`.
type Psds = Vec<Vec<Vec<f64>>>;

struct Ctx<'a> {
    opts: &'a DiagnoseOptions,
    cache: &'a SimCache,
    /// The nominal site (the DSP's configuration, the sensors).
    site: &'a Site,
    plan: FeaturePlan,
    passages: Vec<PassageTruth>,
    /// The conditions at which the quasi-static shape is evaluated while `passages` differ
    /// from them (the speed calibration's simulations at speed x e^(+-0.1)); None: `passages`.
    /// The measured passages' shape is evaluated at the conditions (their speed and axle
    /// timing), whatever the true speed; a simulation at another speed must be read the same
    /// way, or the derivative describes the shape at the true distances while the measured
    /// features sample it at distances scaled by the DSP's speed error.
    shape_at: Option<Vec<PassageTruth>>,
    windows: Vec<Window>,
    t0_ns: i64,
    fit: Vec<usize>,
    ho: Vec<usize>,
    runs: usize,
    /// Run the operational DSP on every simulated passage (DSP path: the load calibration).
    dsp_qs: bool,
    /// Per-candidate load calibration (DSP path), once the nominal simulations are done.
    recal: Option<Recal>,
    /// Candidates' mean ln(load factor) of the last [`Ctx::track_feats`] call.
    last_ln_load: f64,
    /// DSP path: the nominal twin's strikes per passage and wheel (set after the nominal
    /// simulation). A candidate twin's flat wheels are re-run with a flat length re-calibrated
    /// so that their strikes match the nominal twin's, i.e. the measured impacts the
    /// conditions' flats were fitted to (see [`Ctx::simulate`]).
    flat_ref: Option<Vec<Vec<Option<Strike>>>>,
    /// Re-calibrate the flats of the nominal twin's simulation too (the nominal simulation at
    /// another speed of [`Recal::jac_v`]).
    flat_cal_nominal: bool,
    /// DSP path: per passage, the DSP's view of the nominal twin's simulation and its
    /// sensitivity to the speed (set after the nominal simulations); a candidate twin's
    /// speed and timing are calibrated against it ([`SpeedRef`]).
    speed_ref: Option<Vec<Option<SpeedRef>>>,
    /// The sensors' mean position along the zone, m.
    x_mid: f64,
    /// Physics hash of the nominal site.
    nominal_hash: String,
}

impl Ctx<'_> {
    /// The raw comparison vectors of passage `i` from its window's channels: the PSD with the
    /// quasi-static bands ([`FeaturePlan::psd`]) and the quasi-static shape
    /// ([`features::qs_shape`]) appended, per channel. The shape uses the passage's conditions
    /// (speed, direction, axle timing) to place each axle over each sensor, the same for the
    /// measured and the simulated windows, and leaves out the wheels with a flat on the
    /// sensor's rail (their impacts leak into the low band) unless every wheel has one.
    fn raw_channels(&self, i: usize, chans: &[&[f32]]) -> Vec<Vec<f64>> {
        let p = self.shape_at.as_ref().map_or(&self.passages[i], |s| &s[i]);
        let w = self.windows[i];
        let fs = self.plan.fs_hz;
        let t_w0 = self.t0_ns as f64 * 1e-9 + w.start as f64 / fs;
        chans
            .iter()
            .enumerate()
            .map(|(c, x)| {
                let mut v = self.plan.psd(x);
                let sensor = self.site.sensors.iter().find(|s| s.channel == c);
                let times = |skip_flats: bool| -> Vec<f64> {
                    let Some(s) = sensor else {
                        return Vec::new();
                    };
                    p.axle_offsets_m
                        .iter()
                        .enumerate()
                        .filter(|(a, _)| {
                            !skip_flats
                                || !p.wheels.iter().any(|wt| {
                                    wt.axle_index as usize == *a
                                        && wt.side == s.rail
                                        && wt.flat.is_some()
                                })
                        })
                        .map(|(_, off)| {
                            let t_origin = p.t_axle0_at_origin_ns as f64 * 1e-9 + off / p.speed_mps;
                            t_origin + f64::from(p.direction) * s.position_m / p.speed_mps - t_w0
                        })
                        .collect()
                };
                let mut t = times(true);
                if t.is_empty() {
                    t = times(false);
                }
                v.extend(features::qs_shape(x, fs, p.speed_mps, &t));
                v
            })
            .collect()
    }

    /// Features of track candidate `site` on passages `idx` (simulated, from the cache where
    /// it holds them), with the loads re-calibrated against this twin on the DSP path
    /// ([`Recal`]).
    fn track_feats(&mut self, site: &Site, idx: &[usize]) -> Result<Vec<Vec<f64>>, DiagnoseError> {
        let sims = self.sim_full(site, idx)?;
        let psds: Psds = sims.iter().map(|p| p.psd.clone()).collect();
        let mut f = self.feats(&psds, &vec![None; N_CHANNELS]);
        // Exact speed calibration (`DiagnoseOptions::speed_calibration_exact`; with the
        // calibration on): the passages with a large correction re-simulated at their
        // corrected speed, read at the conditions.
        let mut exact = vec![false; idx.len()];
        if self.recal.is_some() && self.opts.speed_calibration_exact {
            let big: Vec<(usize, usize, f64)> = idx
                .iter()
                .enumerate()
                .filter(|(j, _)| sims[*j].ln_speed.abs() > EXACT_DLN_V)
                .map(|(j, &i)| (j, i, sims[j].ln_speed))
                .collect();
            if !big.is_empty() {
                let moves: Vec<(usize, f64)> = big.iter().map(|&(_, i, d)| (i, d.exp())).collect();
                let r = self.sim_at_speeds(site, &moves, false);
                let psd: Psds = r?.into_iter().map(|p| p.psd).collect();
                let fe = self.feats(&psd, &vec![None; N_CHANNELS]);
                for (&(j, _, _), fe) in big.iter().zip(fe) {
                    f[j] = fe;
                    exact[j] = true;
                }
            }
        }
        let Some(rc) = &self.recal else {
            return Ok(f);
        };
        let np = self.plan.n_per_channel();
        let (mut sum, mut n) = (0.0, 0usize);
        for (j, &i) in idx.iter().enumerate() {
            // Speed: second order in ln v on every feature (the timing is in the simulation).
            let dlv = sims[j].ln_speed;
            if dlv != 0.0 && !exact[j] {
                for (v, d) in f[j].iter_mut().zip(&rc.jac_v[i]) {
                    *v += dlv * d[0] + dlv * dlv * d[1];
                }
            }
            let lr = load_ln_ratio(
                rc.qs_nom[i].as_deref(),
                sims[j].dsp.as_ref().map(|d| d.qs.as_slice()),
            );
            for (r, l) in lr.iter().enumerate() {
                // The candidate's quasi-static peak at the calibrated speed: its peak at the
                // conditions' speed times e^(d ln QS / d ln v * d ln v).
                let [a, b] = rc.qs_dv.get(i).and_then(|q| q[r]).unwrap_or([2.0, 0.0]);
                let l = l.map(|l| l - dlv * a - dlv * dlv * b);
                if let Some(l) = l {
                    sum += l;
                    n += 1;
                    for c in 0..N_CHANNELS {
                        if passages::channel_side(self.site, c).map(|s| s.index()) != Some(r) {
                            continue;
                        }
                        let r = c * np..(c + 1) * np;
                        for (v, d) in f[j][r.clone()].iter_mut().zip(&rc.jac[i][r]) {
                            *v += l * d;
                        }
                    }
                }
            }
        }
        self.last_ln_load = if n > 0 { sum / n as f64 } else { 0.0 };
        Ok(f)
    }

    /// Passages `moves[k].0` simulated on `site` at their speed times `moves[k].1`
    /// ([`at_speed`]: each axle's time at the sensors' mean position kept) and read at the
    /// conditions ([`Ctx::shape_at`]), their flats re-calibrated to the nominal twin's strikes
    /// when `flat_cal_nominal`; the passages are restored after.
    fn sim_at_speeds(
        &mut self,
        site: &Site,
        moves: &[(usize, f64)],
        flat_cal_nominal: bool,
    ) -> Result<Vec<PassageSim>, DiagnoseError> {
        let saved = self.passages.clone();
        for &(i, q) in moves {
            at_speed(&mut self.passages[i], q, self.x_mid);
        }
        self.shape_at = Some(saved.clone());
        self.flat_cal_nominal = flat_cal_nominal;
        let sel: Vec<usize> = moves.iter().map(|m| m.0).collect();
        let r = self.sim_full(site, &sel);
        self.flat_cal_nominal = false;
        self.shape_at = None;
        self.passages = saved;
        r
    }

    /// Simulates passages `idx` on `site` and returns their PSDs (from the cache where it
    /// holds them).
    fn sim_psds(&mut self, site: &Site, idx: &[usize]) -> Result<Psds, DiagnoseError> {
        Ok(self
            .sim_full(site, idx)?
            .into_iter()
            .map(|p| p.psd)
            .collect())
    }

    /// The twin's load ratio of every wheel of passages `idx` on `site` (cached).
    fn sim_load_ratios(
        &mut self,
        site: &Site,
        idx: &[usize],
    ) -> Result<Vec<Vec<f64>>, DiagnoseError> {
        Ok(self
            .sim_full(site, idx)?
            .into_iter()
            .map(|p| p.load_ratios)
            .collect())
    }

    /// Simulated passages `idx` on `site`, from the cache where it holds them.
    fn sim_full(&mut self, site: &Site, idx: &[usize]) -> Result<Vec<PassageSim>, DiagnoseError> {
        let common = serde_json::json!({
            "site": site.physics_hash(),
            "seed": self.opts.seed,
            "twin": self.opts.twin,
            "noise": self.opts.noise_rms_mps2,
            "fade": self.opts.run_fade_m,
            "roughness_min_wl": self.opts.roughness_min_wavelength_m,
            "roughness_per_component": self.opts.roughness_filter_per_component,
            "t0": self.t0_ns,
            "dsp_qs": self.dsp_qs,
            "flat_cal_nominal": self.flat_cal_nominal,
        })
        .to_string();
        let shape_at = |i: usize| {
            self.shape_at.as_ref().map_or(String::new(), |s| {
                format!("|shape at {}", sim_inputs(&s[i]))
            })
        };
        let keys: Vec<String> = idx
            .iter()
            .map(|&i| {
                format!(
                    "{common}|{i}|{}|{}|{}{}",
                    self.windows[i].start,
                    self.windows[i].len,
                    sim_inputs(&self.passages[i]),
                    shape_at(i)
                )
            })
            .collect();
        // Claim the passages nobody holds or simulates.
        let mut mine = Vec::new();
        {
            let mut map = self
                .cache
                .map
                .lock()
                .map_err(|_| DiagnoseError::Input("simulation cache poisoned".into()))?;
            for (j, k) in keys.iter().enumerate() {
                if !map.contains_key(k) {
                    map.insert(k.clone(), None);
                    mine.push(j);
                }
            }
        }
        let computed = if mine.is_empty() {
            Ok(Vec::new())
        } else {
            let sel: Vec<usize> = mine.iter().map(|&j| idx[j]).collect();
            self.simulate(site, &sel)
        };
        let mut map = self
            .cache
            .map
            .lock()
            .map_err(|_| DiagnoseError::Input("simulation cache poisoned".into()))?;
        match computed {
            Ok(c) => {
                for (j, p) in mine.iter().zip(c) {
                    map.insert(keys[*j].clone(), Some(Arc::new(p)));
                }
                self.cache.ready.notify_all();
            }
            Err(e) => {
                for j in &mine {
                    map.remove(&keys[*j]);
                }
                self.cache.ready.notify_all();
                return Err(e);
            }
        }
        let mut out = Vec::with_capacity(idx.len());
        for k in &keys {
            loop {
                match map.get(k) {
                    Some(Some(p)) => {
                        out.push(p.as_ref().clone());
                        break;
                    }
                    Some(None) => {
                        map = self.cache.ready.wait(map).map_err(|_| {
                            DiagnoseError::Input("simulation cache poisoned".into())
                        })?;
                    }
                    None => {
                        // Its simulating diagnosis failed: simulate it here.
                        drop(map);
                        let i = idx[keys.iter().position(|x| x == k).unwrap_or(0)];
                        let p = self.simulate(site, &[i])?;
                        map = self.cache.map.lock().map_err(|_| {
                            DiagnoseError::Input("simulation cache poisoned".into())
                        })?;
                        if let Some(p) = p.into_iter().next() {
                            map.insert(k.clone(), Some(Arc::new(p)));
                        }
                    }
                }
            }
        }
        Ok(out)
    }

    /// Simulates passages `idx` on `site`.
    fn simulate(&mut self, site: &Site, idx: &[usize]) -> Result<Vec<PassageSim>, DiagnoseError> {
        let model = TwinModel::new(site, &self.opts.twin)?;
        let mut all_runs = Vec::new();
        let mut spans = Vec::new();
        for &i in idx {
            let r = passages::wheel_runs(
                site,
                &self.passages[i],
                self.t0_ns,
                self.opts.seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                self.opts.roughness_min_wavelength_m,
                self.opts.roughness_filter_per_component,
            );
            spans.push((all_runs.len(), r.len()));
            all_runs.extend(r);
        }
        let mut results = passages::run_all(&model, &all_runs, self.opts.threads)?;
        self.runs += all_runs.len();
        // The run index of every wheel of the truth (wheel_runs skips wheels whose axle has
        // no offset).
        let run_of: Vec<Vec<Option<usize>>> = idx
            .iter()
            .zip(&spans)
            .map(|(&i, &(a, n))| {
                let p = &self.passages[i];
                let mut k = a;
                p.wheels
                    .iter()
                    .map(|w| {
                        if p.axle_offsets_m.get(w.axle_index as usize).is_some() && k < a + n {
                            k += 1;
                            Some(k - 1)
                        } else {
                            None
                        }
                    })
                    .collect()
            })
            .collect();
        // Per-candidate flat calibration (DSP path): the conditions' flat lengths were fitted
        // on the nominal twin; on another track the same flat strikes differently (softer pads
        // ring more), so each flat wheel is re-run with its length scaled until its strike's
        // mean ln ratio of peak and RMS to the nominal twin's is below 0.03: a step assuming
        // the features go as the length (as the conditions' search), then one secant step.
        // Only the flat wheels are re-run (a few per passage).
        let is_nominal = site.physics_hash() == self.nominal_hash;
        if let Some(fref) = self
            .flat_ref
            .as_ref()
            .filter(|_| !is_nominal || self.flat_cal_nominal)
        {
            let fs = self.plan.fs_hz;
            // Mean ln ratio of a strike's peak and RMS to the reference's.
            let misfit = |c: [f64; 2], r: [f64; 2]| 0.5 * ((c[0] / r[0]).ln() + (c[1] / r[1]).ln());
            // Run index, passage slot in `idx`, wheel, lengths tried with their misfits.
            type Todo = (usize, usize, usize, Vec<(f64, f64)>);
            let mut todo: Vec<Todo> = Vec::new();
            for (j, &i) in idx.iter().enumerate() {
                for (w, wt) in self.passages[i].wheels.iter().enumerate() {
                    let (Some(f), Some(k), Some(Some((x, r)))) =
                        (wt.flat, run_of[j][w], fref[i].get(w))
                    else {
                        continue;
                    };
                    let Some((_, c)) =
                        conditions::wheel_impact(&results[k], fs, self.t0_ns, Some(*x))
                    else {
                        continue;
                    };
                    let m = misfit(c, *r);
                    if m.is_finite() && m.abs() > 0.03 {
                        todo.push((k, j, w, vec![(f.length_m, m)]));
                    }
                }
            }
            for _step in 0..2 {
                let mut jobs = Vec::new();
                for (t, (k, _, _, tried)) in todo.iter().enumerate() {
                    let &(l1, m1) = tried.last().unwrap_or(&(0.0, 0.0));
                    if m1.abs() <= 0.03 || !(l1.is_finite() && l1 > 0.0) {
                        continue;
                    }
                    let slope = if tried.len() >= 2 {
                        let (l0, m0) = tried[tried.len() - 2];
                        ((m1 - m0) / (l1.ln() - l0.ln())).clamp(0.3, 3.0)
                    } else {
                        1.0
                    };
                    let s = if slope.is_finite() { slope } else { 1.0 };
                    let l0 = tried[0].0;
                    let l = (l1 * (-m1 / s).exp())
                        .clamp(l0 / 2.5, l0 * 2.5)
                        .clamp(0.005, 0.15);
                    let mut run = all_runs[*k].clone();
                    if let Some(f) = run.flat.as_mut() {
                        let q = l / f.length_m;
                        f.length_m = l;
                        f.depth_m = f.depth_m.map(|d| d * q * q);
                    }
                    jobs.push((t, run));
                }
                if jobs.is_empty() {
                    break;
                }
                let runs: Vec<flatd_twin::WheelRun> = jobs.iter().map(|j| j.1.clone()).collect();
                let res = passages::run_all(&model, &runs, self.opts.threads)?;
                self.runs += runs.len();
                for ((t, run), r) in jobs.into_iter().zip(res) {
                    let (k, j, w, tried) = &mut todo[t];
                    let reference = fref[idx[*j]].get(*w).copied().flatten();
                    let m = reference
                        .and_then(|(x, rf)| {
                            conditions::wheel_impact(&r, fs, self.t0_ns, Some(x))
                                .map(|(_, c)| misfit(c, rf))
                        })
                        .filter(|m| m.is_finite());
                    let Some(m) = m else { continue };
                    let l = run.flat.map_or(0.0, |f| f.length_m);
                    let best = tried
                        .iter()
                        .map(|x| x.1.abs())
                        .fold(f64::INFINITY, f64::min);
                    tried.push((l, m));
                    if m.abs() < best {
                        results[*k] = r;
                        all_runs[*k] = run;
                    }
                }
            }
        }
        let mut out = Vec::with_capacity(idx.len());
        for (j, &i) in idx.iter().enumerate() {
            let (a, n) = spans[j];
            let w = self.windows[i];
            // What the DSP reports of this simulated passage (seeded noise per passage: the
            // same for every candidate).
            let dsp = if self.dsp_qs {
                conditions::sim_quasi_static(
                    self.site,
                    &results[a..a + n],
                    self.plan.fs_hz,
                    self.t0_ns,
                    self.opts.noise_rms_mps2,
                    self.opts.seed ^ 0x0005_AFE5 ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                    self.opts.run_fade_m,
                )?
                .map(|axles| DspView::new(&axles))
            } else {
                None
            };
            // Per-candidate speed calibration (DSP path, see `SpeedRef`), applied to second
            // order in `track_feats`.
            let ln_speed = match (&self.speed_ref, &dsp) {
                (Some(sr), Some(d)) if !is_nominal => {
                    sr[i].as_ref().and_then(|sr| sr.correction(d))
                }
                _ => None,
            }
            .unwrap_or(0.0);
            let mut ch =
                passages::superpose(&results[a..a + n], w.start, w.len, self.opts.run_fade_m);
            let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(
                self.opts.seed.wrapping_add(1 + i as u64),
            );
            for x in ch.iter_mut() {
                passages::add_noise(x, self.opts.noise_rms_mps2, &mut rng);
            }
            let refs: Vec<&[f32]> = ch.iter().map(|x| x.as_slice()).collect();
            let psd = self.raw_channels(i, &refs);
            let p = &self.passages[i];
            let load_ratios = run_of[j]
                .iter()
                .map(|k| k.map_or(f64::NAN, |k| results[k].load_ratio))
                .collect();
            let impacts = run_of[j]
                .iter()
                .zip(&p.wheels)
                .map(|(k, w)| {
                    let k = (*k)?;
                    w.flat?;
                    conditions::wheel_impact(&results[k], self.plan.fs_hz, self.t0_ns, None)
                })
                .collect();
            out.push(PassageSim {
                psd,
                load_ratios,
                dsp,
                ln_speed,
                impacts,
            });
        }
        Ok(out)
    }

    /// Per-channel gains of an effect's filters at the PSD bins (with the floor they leave).
    fn gains(&self, e: &Effect) -> Vec<Option<(Vec<f64>, f64)>> {
        let floor = if e.filters_before_noise() {
            self.plan.white_floor(self.opts.noise_rms_mps2)
        } else {
            0.0
        };
        (0..N_CHANNELS)
            .map(|c| {
                e.channel_filter(c, self.plan.fs_hz)
                    .map(|s| (self.plan.gain_of(&s), floor))
            })
            .collect()
    }

    /// Feature vectors `[passage][channel * n + feature]` with per-channel gains.
    fn feats(&self, psds: &Psds, gains: &[Option<(Vec<f64>, f64)>]) -> Vec<Vec<f64>> {
        let n = self.plan.n_per_channel();
        psds.iter()
            .map(|p| {
                let mut f = vec![0.0; N_CHANNELS * n];
                for c in 0..N_CHANNELS {
                    let g = gains
                        .get(c)
                        .and_then(|g| g.as_ref())
                        .map(|(g, f)| (g.as_slice(), *f));
                    self.plan.features(&p[c], g, &mut f[c * n..(c + 1) * n]);
                }
                f
            })
            .collect()
    }
}

/// Mean ln(nominal / candidate) of the DSP's quasi-static peaks over the axles, per rail (None
/// when a rail has no valid pair or the axle counts differ).
fn load_ln_ratio(nom: Option<&[[f64; 2]]>, cand: Option<&[[f64; 2]]>) -> [Option<f64>; 2] {
    let (Some(a), Some(b)) = (nom, cand) else {
        return [None, None];
    };
    if a.len() != b.len() {
        return [None, None];
    }
    let mut out = [None, None];
    for (r, o) in out.iter_mut().enumerate() {
        let v: Vec<f64> = a
            .iter()
            .zip(b)
            .filter(|(x, y)| x[r] > 0.0 && y[r] > 0.0)
            .map(|(x, y)| (x[r] / y[r]).ln())
            .collect();
        if !v.is_empty() {
            *o = Some(v.iter().sum::<f64>() / v.len() as f64);
        }
    }
    out
}

/// What a re-simulation of a passage uses of its truth (not the measured outcome: load ratios
/// and impacts of the truth come from the measured site and must not split the cache).
fn sim_inputs(p: &PassageTruth) -> String {
    let wheels: Vec<serde_json::Value> = p
        .wheels
        .iter()
        .map(|w| serde_json::json!([w.axle_index, w.side, w.static_load_n, w.flat]))
        .collect();
    serde_json::json!([
        p.direction,
        p.speed_mps,
        p.t_axle0_at_origin_ns,
        p.axle_offsets_m,
        wheels
    ])
    .to_string()
}

fn pick<T: Clone>(v: &[T], idx: &[usize]) -> Vec<T> {
    idx.iter().map(|&i| v[i].clone()).collect()
}

/// Quadratic (Lagrange) interpolation of feature sets known at three parameter values.
fn interp3(u: [f64; 3], f: [&Vec<Vec<f64>>; 3], x: f64) -> Vec<Vec<f64>> {
    let l0 = (x - u[1]) * (x - u[2]) / ((u[0] - u[1]) * (u[0] - u[2]));
    let l1 = (x - u[0]) * (x - u[2]) / ((u[1] - u[0]) * (u[1] - u[2]));
    let l2 = (x - u[0]) * (x - u[1]) / ((u[2] - u[0]) * (u[2] - u[1]));
    f[0].iter()
        .zip(f[1])
        .zip(f[2])
        .map(|((a, b), c)| {
            a.iter()
                .zip(b)
                .zip(c)
                .map(|((a, b), c)| l0 * a + l1 * b + l2 * c)
                .collect()
        })
        .collect()
}

/// Diagnoses a measured recording against the site's nominal twin. `progress` gets the
/// fraction done.
pub fn diagnose(
    site: &Site,
    measured: &Measured,
    opts: &DiagnoseOptions,
    progress: &dyn Fn(f64),
) -> Result<Diagnosis, DiagnoseError> {
    diagnose_cached(site, measured, opts, &SimCache::new(), progress)
}

/// As [`diagnose`], re-using (and filling) `cache` of simulated passages: diagnoses of
/// recordings with the same passages (same truth, same recording time base) share the nominal
/// and bracketing simulations.
pub fn diagnose_cached(
    site: &Site,
    measured: &Measured,
    opts: &DiagnoseOptions,
    cache: &SimCache,
    progress: &dyn Fn(f64),
) -> Result<Diagnosis, DiagnoseError> {
    if (measured.fs_hz - site.fs_hz).abs() > 1e-6 * site.fs_hz {
        return Err(DiagnoseError::Input(format!(
            "sample rate {} Hz differs from the site's {} Hz",
            measured.fs_hz, site.fs_hz
        )));
    }
    let n = measured.channels[0].len();
    if let Some(c) = measured.channels.iter().position(|c| c.len() != n) {
        return Err(DiagnoseError::Input(format!(
            "channel {c} has {} samples, channel 0 has {n}",
            measured.channels[c].len()
        )));
    }
    let source = opts.conditions.unwrap_or(if measured.truth.is_some() {
        ConditionsSource::Truth
    } else {
        ConditionsSource::Dsp
    });
    let (truth, conditions) = match source {
        ConditionsSource::Truth => {
            let t = measured.truth.clone().ok_or_else(|| {
                DiagnoseError::Input(
                    "conditions from the truth asked for, but the recording has no wheels' \
                     truth (use the DSP conditions)"
                        .into(),
                )
            })?;
            let r = ConditionsReport::truth(&t);
            (t, r)
        }
        ConditionsSource::Dsp => estimate_conditions(site, measured, opts)?,
    };
    let truth = &truth;
    let mut passages_ok = Vec::new();
    let mut windows = Vec::new();
    for p in truth {
        if let Some(w) = passages::window(site, p, measured.t0_ns, site.fs_hz, n) {
            if w.len >= 2 * features::NFFT {
                passages_ok.push(p.clone());
                windows.push(w);
            }
        }
    }
    if passages_ok.len() < opts.min_passages.max(2) {
        return Err(DiagnoseError::Input(format!(
            "{} usable passages inside the recording, need at least {}",
            passages_ok.len(),
            opts.min_passages.max(2)
        )));
    }
    let bay0 = site.bays_m.iter().sum::<f64>() / site.bays_m.len().max(1) as f64;
    // First pinned-pinned frequency of a UIC60 on 0.6 m is about 1.05 kHz; it scales as 1/s^2.
    let f_pp = 1050.0 * (0.6 / bay0).powi(2);
    let plan = FeaturePlan::new(site.fs_hz, f_pp);
    let np = plan.n_per_channel();
    let n_bands = plan.bins.len();
    let nf = np * N_CHANNELS;
    let fit: Vec<usize> = (0..passages_ok.len()).step_by(2).collect();
    let ho: Vec<usize> = (1..passages_ok.len()).step_by(2).collect();
    let mut ctx = Ctx {
        opts,
        cache,
        site,
        plan,
        passages: passages_ok,
        windows,
        t0_ns: measured.t0_ns,
        fit,
        ho,
        runs: 0,
        dsp_qs: source == ConditionsSource::Dsp,
        recal: None,
        last_ln_load: 0.0,
        flat_ref: None,
        flat_cal_nominal: false,
        speed_ref: None,
        shape_at: None,
        x_mid: site.sensors.iter().map(|s| s.position_m).sum::<f64>()
            / site.sensors.len().max(1) as f64,
        nominal_hash: site.physics_hash(),
    };
    let meas_psd: Psds = (0..ctx.passages.len())
        .map(|i| {
            let w = ctx.windows[i];
            let refs: Vec<&[f32]> = measured
                .channels
                .iter()
                .map(|c| &c[w.start..w.start + w.len])
                .collect();
            ctx.raw_channels(i, &refs)
        })
        .collect();
    let no_gain: Vec<Option<(Vec<f64>, f64)>> = vec![None; N_CHANNELS];
    let meas_f = ctx.feats(&meas_psd, &no_gain);
    let (fit_i, ho_i) = (ctx.fit.clone(), ctx.ho.clone());
    let mf_fit = pick(&meas_f, &fit_i);
    let mf_ho = pick(&meas_f, &ho_i);

    // Nominal.
    let all: Vec<usize> = (0..ctx.passages.len()).collect();
    let nom_sims = ctx.sim_full(site, &all)?;
    let nom_psd: Psds = nom_sims.iter().map(|p| p.psd.clone()).collect();
    let nom_f = ctx.feats(&nom_psd, &no_gain);
    if ctx.dsp_qs {
        ctx.flat_ref = Some(nom_sims.iter().map(|p| p.impacts.clone()).collect());
        // The derivative of every feature in ln(load), nominal twin, for the per-candidate
        // load calibration (see `Recal`).
        let saved = ctx.passages.clone();
        for p in ctx.passages.iter_mut() {
            for w in p.wheels.iter_mut() {
                w.static_load_n *= RECAL_DLN.exp();
            }
        }
        let hi = ctx.sim_psds(site, &all);
        ctx.passages = saved;
        let hi_f = ctx.feats(&hi?, &no_gain);
        // `DiagnoseOptions::speed_calibration` (default on; see `docs/discrepancy.md`).
        let (jac_v, qs_dv) = if opts.speed_calibration {
            // The derivatives in ln(speed) for the per-candidate speed calibration (see
            // `SpeedRef`): every passage at speed x e^(+-RECAL_DLN_V) with each axle's time at the
            // sensors' mean position kept (the axles' time differences kept, so the offsets
            // scale with the speed), its flats re-calibrated to the same strikes as at the
            // conditions' speed (the measured strikes are what the flats reproduce). Both signs:
            // the candidates need both (a void on either side of a sensor bay), up to about 0.15.
            let mut speed_sims: Vec<Vec<PassageSim>> = Vec::new();
            for sgn in [1.0, -1.0] {
                let q = (sgn * RECAL_DLN_V).exp();
                let moves: Vec<(usize, f64)> = all.iter().map(|&i| (i, q)).collect();
                speed_sims.push(ctx.sim_at_speeds(site, &moves, true)?);
            }
            let (up, dn) = (&speed_sims[0], &speed_sims[1]);
            let feats_of = |v: &[PassageSim]| -> Vec<Vec<f64>> {
                let psd: Psds = v.iter().map(|p| p.psd.clone()).collect();
                ctx.feats(&psd, &no_gain)
            };
            let (up_f, dn_f) = (feats_of(up), feats_of(dn));
            let h = RECAL_DLN_V;
            let mut qs_dv = Vec::new();
            let mut speed_ref = Vec::new();
            for ((n, u), d) in nom_sims.iter().zip(up).zip(dn) {
                let (nd, ud, dd) = (n.dsp.as_ref(), u.dsp.as_ref(), d.dsp.as_ref());
                // ln QS(d ln v) / QS(0) = a d ln v + b d ln v^2 per rail: mean ln(fast or slow /
                // nominal) over the axles.
                fn qs(x: Option<&DspView>) -> Option<&[[f64; 2]]> {
                    x.map(|d| d.qs.as_slice())
                }
                let lu = load_ln_ratio(qs(ud), qs(nd));
                let ld = load_ln_ratio(qs(dd), qs(nd));
                qs_dv.push([0, 1].map(|r| match (lu[r], ld[r]) {
                    (Some(a), Some(b)) => Some([(a - b) / (2.0 * h), (a + b) / (2.0 * h * h)]),
                    _ => None,
                }));
                speed_ref.push(match (nd, ud, dd) {
                    (Some(nd), Some(ud), Some(dd))
                        if nd.speed_mps.len() == ud.speed_mps.len()
                            && nd.speed_mps.len() == dd.speed_mps.len() =>
                    {
                        let dv = (ud.ln_speed() - dd.ln_speed()) / (2.0 * h);
                        Some(SpeedRef {
                            nominal: nd.clone(),
                            dv: if dv.is_finite() {
                                dv.clamp(0.5, 1.5)
                            } else {
                                1.0
                            },
                        })
                    }
                    _ => None,
                });
            }
            ctx.speed_ref = Some(speed_ref);
            let jac_v: Vec<Vec<[f64; 2]>> = up_f
                .iter()
                .zip(&dn_f)
                .zip(&nom_f)
                .map(|((u, d), n)| {
                    u.iter()
                        .zip(d)
                        .zip(n)
                        .map(|((u, d), n)| [(u - d) / (2.0 * h), (u - 2.0 * n + d) / (2.0 * h * h)])
                        .collect()
                })
                .collect();
            (jac_v, qs_dv)
        } else {
            (Vec::new(), Vec::new())
        };
        ctx.recal = Some(Recal {
            jac: hi_f
                .iter()
                .zip(&nom_f)
                .map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y) / RECAL_DLN).collect())
                .collect(),
            qs_nom: nom_sims
                .iter()
                .map(|p| p.dsp.as_ref().map(|d| d.qs.clone()))
                .collect(),
            jac_v,
            qs_dv,
        });
    }
    progress(0.15);
    let nf_fit = pick(&nom_f, &fit_i);
    let nf_ho = pick(&nom_f, &ho_i);
    let diffs = |m: &[Vec<f64>], s: &[Vec<f64>]| -> Vec<Vec<f64>> {
        m.iter()
            .zip(s)
            .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x - y).collect())
            .collect()
    };
    let var_fit = features::pooled_variance(&diffs(&mf_fit, &nf_fit), np);
    let var_ho = features::pooled_variance(&diffs(&mf_ho, &nf_ho), np);
    let (d0_fit, _) = features::discrepancy(&mf_fit, &nf_fit, &var_fit);
    let (d0_ho, z0) = features::discrepancy(&mf_ho, &nf_ho, &var_ho);
    let pen = (nf as f64).ln();
    let nominal_score = nf as f64 * d0_ho;
    let nom_psd_fit = pick(&nom_psd, &fit_i);
    let nom_psd_ho = pick(&nom_psd, &ho_i);

    let mut cands: Vec<CandidateScore> = Vec::new();

    // Track candidates: fit by three simulations and quadratic interpolation of the features,
    // refined by a fourth at the interpolated optimum, then one held-out simulation. Each is
    // (make, three bracketing parameter values, scan range, group, the middle value is the
    // nominal model).
    type Make = Box<dyn Fn(f64) -> Effect>;
    type TrackCand = (Make, [f64; 3], [f64; 2], &'static str, bool);
    let mut track_cands: Vec<TrackCand> = vec![
        (
            Box::new(|u: f64| Effect::PadStiffness { scale: u.exp() }),
            [0.5f64.ln(), 0.0, 2f64.ln()],
            [0.3f64.ln(), 3.3f64.ln()],
            "pad_stiffness",
            true,
        ),
        (
            Box::new(|u: f64| Effect::BallastStiffness { scale: u.exp() }),
            [0.4f64.ln(), 0.0, 2.5f64.ln()],
            [0.25f64.ln(), 4f64.ln()],
            "ballast_stiffness",
            true,
        ),
        // Constant-loss pads instead of the nominal law: not a member of the family, so all
        // three bracketing points are simulated (loss factor 0.06, 0.15, 0.35, log scale).
        (
            Box::new(|u: f64| Effect::PadDamping {
                loss_factor: u.exp(),
            }),
            [0.06f64.ln(), 0.15f64.ln(), 0.35f64.ln()],
            [0.03f64.ln(), 0.45f64.ln()],
            "pad_damping",
            false,
        ),
    ];
    // One spacing candidate per bay holding a sensor, one voided-sleeper candidate per sleeper
    // bounding such a bay; only the best of each group after the bracketing simulations goes
    // on.
    let bays = sensor_bays(site);
    for &b in &bays {
        let nominal_bay = site.bays_m.get(b).copied().unwrap_or(0.6);
        track_cands.push((
            Box::new(move |u: f64| Effect::BaySpacing {
                bay: b,
                spacing_m: nominal_bay * (1.0 + u),
            }),
            [-0.1, 0.0, 0.1],
            [-0.15, 0.15],
            "bay_spacing",
            true,
        ));
    }
    let mut sleepers: Vec<usize> = bays.iter().flat_map(|&b| [b, b + 1]).collect();
    sleepers.sort_unstable();
    sleepers.dedup();
    for &sl in &sleepers {
        // Parameter: the ballast factor itself (nominal 1; brackets 0.5 and 0.1).
        track_cands.push((
            Box::new(move |u: f64| Effect::VoidedSleeper {
                sleeper: sl,
                ballast_factor: u.clamp(0.0, 10.0),
            }),
            [0.1, 0.5, 1.0],
            [0.0, 1.3],
            "voided_sleeper",
            false,
        ));
    }
    let scan = |pts: &Vec<(f64, Vec<Vec<f64>>)>, lo: f64, hi: f64| -> (f64, f64) {
        let mut p3: Vec<&(f64, Vec<Vec<f64>>)> = pts.iter().collect();
        p3.sort_by(|a, b| a.0.total_cmp(&b.0));
        let uu = [p3[0].0, p3[1].0, p3[2].0];
        let ff = [&p3[0].1, &p3[1].1, &p3[2].1];
        let mut best = (f64::INFINITY, uu[1]);
        for k in 0..=200 {
            let x = lo + (hi - lo) * k as f64 / 200.0;
            let f = interp3(uu, ff, x);
            let (d, _) = features::discrepancy(&mf_fit, &f, &var_fit);
            if d < best.0 {
                best = (d, x);
            }
        }
        (best.1, best.0)
    };
    // Stage 1: bracketing simulations and a first scan.
    let n_tc = track_cands.len() as f64 + 3.0;
    let mut stage1 = Vec::new();
    for (ci, (make, u, range, _, nominal_mid)) in track_cands.iter().enumerate() {
        let mut pts: Vec<(f64, Vec<Vec<f64>>)> = Vec::new();
        for (k, &ui) in u.iter().enumerate() {
            if k == 1 && *nominal_mid {
                pts.push((ui, nf_fit.clone()));
                continue;
            }
            let e = make(ui);
            // A voided-sleeper factor of 1 is the nominal model.
            if matches!(e, Effect::VoidedSleeper { ballast_factor, .. } if ballast_factor == 1.0) {
                pts.push((ui, nf_fit.clone()));
                continue;
            }
            pts.push((ui, ctx.track_feats(&e.apply_site(site), &fit_i)?));
        }
        let (u1, d1) = scan(&pts, range[0], range[1]);
        stage1.push((ci, pts, u1, d1));
        progress(0.15 + 0.75 * (ci + 1) as f64 / n_tc);
    }
    // The best of each group, then the finalists by fitted discrepancy.
    let mut best_of: HashMap<&'static str, (usize, f64)> = HashMap::new();
    for st in &stage1 {
        let g = track_cands[st.0].3;
        let e = best_of.entry(g).or_insert((st.0, st.3));
        if st.3 < e.1 {
            *e = (st.0, st.3);
        }
    }
    stage1.retain(|st| best_of.get(track_cands[st.0].3).map(|b| b.0) == Some(st.0));
    stage1.sort_by(|a, b| a.3.total_cmp(&b.3));
    let n_final = opts.track_finalists.max(1).min(stage1.len());
    for st in stage1.iter().skip(n_final) {
        let e = track_cands[st.0].0(st.2);
        cands.push(CandidateScore {
            cause: e.id().into(),
            parameters: e.parameters(),
            score: f64::NAN,
            discrepancy_fit: st.3,
            discrepancy_held_out: f64::NAN,
            effect: e,
        });
    }
    stage1.truncate(n_final);
    // Stage 2: refine, then score on the held-out passages.
    for (k, (ci, mut pts, u1, _)) in stage1.into_iter().enumerate() {
        let (make, _, range, _, _) = &track_cands[ci];
        let e1 = make(u1);
        pts.push((u1, ctx.track_feats(&e1.apply_site(site), &fit_i)?));
        // Refine on the three points nearest to u1.
        pts.sort_by(|a, b| (a.0 - u1).abs().total_cmp(&(b.0 - u1).abs()));
        pts.truncate(3);
        let lo = pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
        let hi = pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
        let span = hi - lo;
        let u2 = if span > 1e-9 {
            scan(
                &pts,
                (lo - 0.25 * span).max(range[0]),
                (hi + 0.25 * span).min(range[1]),
            )
            .0
        } else {
            u1
        };
        let e2 = make(u2);
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let f_fit2 = interp3(
            [pts[0].0, pts[1].0, pts[2].0],
            [&pts[0].1, &pts[1].1, &pts[2].1],
            u2,
        );
        let (dfit, _) = features::discrepancy(&mf_fit, &f_fit2, &var_fit);
        let fho = ctx.track_feats(&e2.apply_site(site), &ho_i)?;
        let (dho, _) = features::discrepancy(&mf_ho, &fho, &var_ho);
        cands.push(CandidateScore {
            cause: e2.id().into(),
            parameters: e2.parameters(),
            score: nf as f64 * dho + e2.n_params() as f64 * pen,
            discrepancy_fit: dfit,
            discrepancy_held_out: dho,
            effect: e2,
        });
        progress(0.15 + 0.75 * (track_cands.len() + k + 1) as f64 / n_tc);
    }

    // Sensor-side candidates: the filter's power gain applied to the nominal PSDs.
    let fs = site.fs_hz;
    let log_grid = |lo: f64, hi: f64, n: usize| -> Vec<f64> {
        (0..n)
            .map(|k| lo * (hi / lo).powf(k as f64 / (n - 1) as f64))
            .collect()
    };
    let eval = |e: &Effect, psd: &Psds, m: &[Vec<f64>], var: &[f64]| -> f64 {
        features::discrepancy(m, &ctx.feats(psd, &ctx.gains(e)), var).0
    };
    // Mount resonance: coarse grid over channel, f_n, zeta, then a local refinement.
    let mut best_m = (
        f64::INFINITY,
        Effect::MountResonance {
            channel: 0,
            f_n_hz: 1000.0,
            damping_ratio: 0.05,
        },
    );
    for c in 0..N_CHANNELS {
        for &f in &log_grid(300.0, 0.4 * fs, 40) {
            for &zeta in &log_grid(0.01, 0.5, 8) {
                let e = Effect::MountResonance {
                    channel: c,
                    f_n_hz: f,
                    damping_ratio: zeta,
                };
                let d = eval(&e, &nom_psd_fit, &mf_fit, &var_fit);
                if d < best_m.0 {
                    best_m = (d, e);
                }
            }
        }
    }
    // Three rounds of local refinement, each shrinking the box around the current best (the
    // coarse grid steps are 9 % in f_n and a factor 1.75 in zeta).
    for (rf, rz) in [(1.12, 2.5), (1.04, 1.4), (1.015, 1.12)] {
        let Effect::MountResonance {
            channel,
            f_n_hz,
            damping_ratio,
        } = best_m.1
        else {
            break;
        };
        for &f in &log_grid(f_n_hz / rf, f_n_hz * rf, 15) {
            for &zeta in &log_grid(damping_ratio / rz, damping_ratio * rz, 15) {
                let e = Effect::MountResonance {
                    channel,
                    f_n_hz: f,
                    damping_ratio: zeta.min(2.0),
                };
                let d = eval(&e, &nom_psd_fit, &mf_fit, &var_fit);
                if d < best_m.0 {
                    best_m = (d, e);
                }
            }
        }
    }
    // Low-pass: order 1..8, cut-off on a grid, then local refinement.
    let mut best_l = (
        f64::INFINITY,
        Effect::LowPass {
            order: 4,
            cutoff_hz: 5000.0,
        },
    );
    for order in 1..=8u32 {
        for &f in &log_grid(500.0, 0.4 * fs, 40) {
            let e = Effect::LowPass {
                order,
                cutoff_hz: f,
            };
            let d = eval(&e, &nom_psd_fit, &mf_fit, &var_fit);
            if d < best_l.0 {
                best_l = (d, e);
            }
        }
    }
    if let Effect::LowPass { order, cutoff_hz } = best_l.1 {
        for &f in &log_grid(cutoff_hz / 1.1, cutoff_hz * 1.1, 31) {
            let e = Effect::LowPass {
                order,
                cutoff_hz: f,
            };
            let d = eval(&e, &nom_psd_fit, &mf_fit, &var_fit);
            if d < best_l.0 {
                best_l = (d, e);
            }
        }
    }
    for (dfit, e) in [best_m, best_l] {
        let dho = eval(&e, &nom_psd_ho, &mf_ho, &var_ho);
        cands.push(CandidateScore {
            cause: e.id().into(),
            parameters: e.parameters(),
            score: nf as f64 * dho + e.n_params() as f64 * pen,
            discrepancy_fit: dfit,
            discrepancy_held_out: dho,
            effect: e,
        });
    }
    cands.sort_by(|a, b| a.score.total_cmp(&b.score));
    let _ = d0_fit;

    let named = cands
        .first()
        .filter(|c| nominal_score - c.score > opts.significance)
        .cloned();
    let effect = named.as_ref().map(|c| c.effect);
    let extended = ExtendedModel::new(site, effect);

    // Held-out features of the extended model (for the report).
    ctx.last_ln_load = 0.0;
    let ext_f_ho = match effect {
        Some(e) if e.is_track_effect() => ctx.track_feats(&e.apply_site(site), &ho_i)?,
        Some(e) => ctx.feats(&nom_psd_ho, &ctx.gains(&e)),
        None => nf_ho.clone(),
    };
    let load_factor_extended = (ctx.recal.is_some() && effect.is_some_and(|e| e.is_track_effect()))
        .then(|| ctx.last_ln_load.exp());
    let (d1_ho, z1) = features::discrepancy(&mf_ho, &ext_f_ho, &var_ho);
    let nom_lr = ctx.sim_load_ratios(site, &ho_i)?;
    let ext_lr = match effect {
        Some(e) if e.is_track_effect() => ctx.sim_load_ratios(&e.apply_site(site), &ho_i)?,
        _ => nom_lr.clone(),
    };
    let mut acc = [0.0f64; 4];
    let mut n_lr = 0usize;
    for (j, &i) in ho_i.iter().enumerate() {
        for (w, wt) in ctx.passages[i].wheels.iter().enumerate() {
            let (a, b) = (nom_lr[j][w], ext_lr[j][w]);
            let t = wt.load_ratio;
            if wt.flat.is_some() && t.is_finite() && t > 0.0 && a.is_finite() && b.is_finite() {
                acc[0] += ((a - t) / t).abs();
                acc[1] += ((b - t) / t).abs();
                acc[2] += (a - t) / t;
                acc[3] += (b - t) / t;
                n_lr += 1;
            }
        }
    }
    let twin_load_ratio = (n_lr > 0).then(|| {
        let m = n_lr as f64;
        LoadRatioCheck {
            n_wheels: n_lr,
            rel_error_nominal: acc[0] / m,
            rel_error_extended: acc[1] / m,
            bias_nominal: acc[2] / m,
            bias_extended: acc[3] / m,
        }
    });
    let band_name = |j: usize| {
        if j < n_bands {
            format!(
                "band {:.0}-{:.0} Hz",
                ctx.plan.edges_hz[j],
                ctx.plan.edges_hz[j + 1]
            )
        } else if j == n_bands {
            "pinned-pinned centroid".to_string()
        } else if j < ctx.plan.shape_index() {
            let q = j - n_bands - 1;
            let e = features::LOW_EDGES_HZ;
            format!("quasi-static band {:.0}-{:.0} Hz", e[q], e[q + 1])
        } else {
            format!(
                "quasi-static shape at +-{:.2} m",
                features::SHAPE_DISTANCES_M[j - ctx.plan.shape_index()]
            )
        }
    };
    let mut order: Vec<usize> = (0..nf).collect();
    order.sort_by(|&a, &b| z0[b].abs().total_cmp(&z0[a].abs()));
    let mean_of =
        |f: &[Vec<f64>], k: usize| f.iter().map(|v| v[k]).sum::<f64>() / f.len().max(1) as f64;
    // The 12 features of largest |z| (before or after), each with its mean measured minus
    // simulated difference against `sim`.
    let deviations = |z: &[f64], sim: &[Vec<f64>]| -> Vec<Deviation> {
        let mut by: Vec<usize> = (0..nf).collect();
        by.sort_by(|&a, &b| z[b].abs().total_cmp(&z[a].abs()));
        by.iter()
            .take(12)
            .map(|&k| Deviation {
                channel: k / np,
                feature: band_name(k % np),
                difference: mean_of(&mf_ho, k) - mean_of(sim, k),
                z_before: z0[k],
                z_after: z1[k],
            })
            .collect()
    };
    let worst = deviations(&z0, &nf_ho);
    let worst_after = deviations(&z1, &ext_f_ho);
    // Shares of the mean square z by kind of feature (the PSD bands in five ranges around the
    // pinned-pinned frequency) and by channel.
    let band_groups = [
        (0.0, 0.3 * f_pp),
        (0.3 * f_pp, 0.7 * f_pp),
        (0.7 * f_pp, 1.45 * f_pp),
        (1.45 * f_pp, 3.5 * f_pp),
        (3.5 * f_pp, f64::INFINITY),
    ];
    let group_of = |j: usize| -> String {
        if j < n_bands {
            let fc = (ctx.plan.edges_hz[j] * ctx.plan.edges_hz[j + 1]).sqrt();
            let (lo, hi) = band_groups
                .iter()
                .copied()
                .find(|&(lo, hi)| fc >= lo && fc < hi)
                .unwrap_or(band_groups[4]);
            let lo = lo.max(ctx.plan.edges_hz[0]);
            let hi = hi.min(*ctx.plan.edges_hz.last().unwrap_or(&hi));
            format!("bands {lo:.0}-{hi:.0} Hz")
        } else if j == n_bands {
            "pinned-pinned centroid".into()
        } else if j < ctx.plan.shape_index() {
            "quasi-static bands".into()
        } else {
            "quasi-static shape".into()
        }
    };
    let shares = |key: &dyn Fn(usize) -> String| -> Vec<DiscrepancyShare> {
        let mut out: Vec<DiscrepancyShare> = Vec::new();
        for k in 0..nf {
            let g = key(k);
            let i = match out.iter().position(|s| s.group == g) {
                Some(i) => i,
                None => {
                    out.push(DiscrepancyShare {
                        group: g,
                        n_features: 0,
                        before: 0.0,
                        after: 0.0,
                    });
                    out.len() - 1
                }
            };
            out[i].n_features += 1;
            out[i].before += z0[k] * z0[k] / nf as f64;
            out[i].after += z1[k] * z1[k] / nf as f64;
        }
        out
    };
    let share_by_feature = shares(&|k| group_of(k % np));
    let share_by_channel = shares(&|k| format!("channel {}", k / np));
    let worst_series = order.first().map(|&k| FeatureSeries {
        channel: k / np,
        feature: band_name(k % np),
        unit: if k % np == n_bands {
            "1/10 octave".into()
        } else if k % np >= ctx.plan.shape_index() {
            "% of peak".into()
        } else {
            "dB".into()
        },
        passage: ctx.ho.clone(),
        measured: mf_ho.iter().map(|v| v[k]).collect(),
        nominal: nf_ho.iter().map(|v| v[k]).collect(),
        extended: ext_f_ho.iter().map(|v| v[k]).collect(),
        z_before: z0[k],
        z_after: z1[k],
    });
    let centres: Vec<f64> = ctx
        .plan
        .edges_hz
        .windows(2)
        .map(|w| (w[0] * w[1]).sqrt())
        .collect();
    let spectra = (0..N_CHANNELS)
        .map(|c| ChannelSpectra {
            channel: c,
            band_hz: centres.clone(),
            measured_db: (0..n_bands).map(|j| mean_of(&mf_ho, c * np + j)).collect(),
            nominal_db: (0..n_bands).map(|j| mean_of(&nf_ho, c * np + j)).collect(),
            extended_db: (0..n_bands)
                .map(|j| mean_of(&ext_f_ho, c * np + j))
                .collect(),
        })
        .collect();
    progress(1.0);
    Ok(Diagnosis {
        cause: named
            .as_ref()
            .map(|c| c.cause.clone())
            .unwrap_or_else(|| "none".into()),
        parameters: named
            .as_ref()
            .map(|c| c.parameters.clone())
            .unwrap_or(serde_json::Value::Null),
        discrepancy_before: (d0_ho - 1.0).max(0.0),
        discrepancy_after: (d1_ho - 1.0).max(0.0),
        gain: if d0_ho > 1.0 {
            1.0 - (d1_ho - 1.0).max(0.0) / (d0_ho - 1.0)
        } else {
            0.0
        },
        mean_square_z_before: d0_ho,
        mean_square_z_after: d1_ho,
        gain_mean_square: if d0_ho > 0.0 {
            1.0 - d1_ho / d0_ho
        } else {
            0.0
        },
        nominal_score,
        candidates: cands,
        extended_model: extended,
        passages_fit: ctx.fit.len(),
        passages_held_out: ctx.ho.len(),
        n_features: nf,
        worst,
        spectra,
        worst_series,
        worst_after,
        share_by_feature,
        share_by_channel,
        wheel_runs: ctx.runs + conditions.wheel_runs,
        twin_load_ratio,
        conditions: Some(conditions),
        product_gain: None,
        load_factor_extended,
    })
}
