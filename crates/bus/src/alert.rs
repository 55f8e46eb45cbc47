//! Alert evaluation (pure): which configured level a wheel reaches, the alert it raises, and the
//! per-wheel history across passages (counts above each level, first exceedance, auto-close).
//!
//! # How the estimate's uncertainty enters
//! By default a level is decided on the estimate itself (its `load_ratio`: the predictive median
//! of the shipped log-output model) and its peak force; the alert carries the standard
//! deviations and the central 95 % intervals so that the person acting on it sees how sure
//! flatd is. Deciding on the estimate keeps the thresholds what the operator configured (the
//! limits in `peers.md` are stated for measured forces, not for a confidence bound). An
//! operator who wants a margin sets `[alerts] decide_on` ([`AlertBasis`]): `lower_95` decides
//! on the lower end of the interval (a level only when the wheel reaches it with 97.5 %
//! probability under the model: fewer, surer alerts), `upper_95` on its upper end (earlier
//! alerts). The interval is the model's own (asymmetric for the log-output model), not
//! mean ± k·std. The alert records which basis decided it.
//!
//! A wheel with no estimate (no model loaded, or inputs that allowed none) raises no alert: an
//! alert always carries a force estimate. Estimates marked out of domain, and records analysed
//! while the detector was unfit, still raise their alert (missing a real flat is worse than a
//! doubtful alarm); their flags travel on the wheel record.

use std::collections::HashMap;

use std::path::Path;

use flatd_types::{
    Alert, AlertBasis, AlertLevel, FlagCode, Side, WheelAddress, WheelEstimate, WheelRecord,
};
use serde::{Deserialize, Serialize};

/// How alerts are decided from the configured levels.
#[derive(Debug, Clone, PartialEq)]
pub struct AlertPolicy {
    /// Configured levels, lowest first (`site.alert_levels`).
    pub levels: Vec<AlertLevel>,
    /// What the levels are decided on (`[alerts] decide_on`).
    pub basis: AlertBasis,
}

impl AlertPolicy {
    /// Policy deciding on the estimate, with the given levels.
    pub fn new(levels: Vec<AlertLevel>) -> Self {
        Self {
            levels,
            basis: AlertBasis::Estimate,
        }
    }

    /// The site's policy: its levels and `[alerts] decide_on`.
    pub fn for_site(site: &flatd_types::Site) -> Self {
        Self {
            levels: site.alert_levels.clone(),
            basis: site.alert_basis,
        }
    }

    /// The (peak force N, load ratio) a level is decided on under [`Self::basis`].
    pub fn decided_values(&self, est: &WheelEstimate) -> (f64, f64) {
        match self.basis {
            AlertBasis::Estimate => (est.peak_force_n, est.load_ratio),
            AlertBasis::Lower95 => (est.force_interval_95_n()[0], est.interval_95()[0]),
            AlertBasis::Upper95 => (est.force_interval_95_n()[1], est.interval_95()[1]),
        }
    }

    /// The highest level whose force OR ratio threshold the estimate reaches (`>=`), if any,
    /// on [`Self::basis`]. Non-finite estimates reach no level.
    ///
    /// A clipped estimate ([`WheelEstimate::clipped`]: every sensor of the rail clipped, so
    /// the figures are biased low) has no upper end, so under `upper_95` it reaches the highest level; under the
    /// other bases it is decided on its values like any other.
    pub fn level_for(&self, est: &WheelEstimate) -> Option<&AlertLevel> {
        if est.clipped && self.basis == AlertBasis::Upper95 {
            return self.levels.iter().max_by_key(|l| l.level);
        }
        let (force_n, ratio) = self.decided_values(est);
        self.levels
            .iter()
            .filter(|l| {
                let by_force = l
                    .peak_force_n
                    .is_some_and(|t| force_n.is_finite() && force_n >= t);
                let by_ratio = l
                    .load_ratio
                    .is_some_and(|t| ratio.is_finite() && ratio >= t);
                by_force || by_ratio
            })
            .max_by_key(|l| l.level)
    }

    /// The alert this wheel record raises, if any, with `seq` 0 (the journal assigns it).
    pub fn evaluate(&self, site_id: &str, rec: &WheelRecord) -> Option<Alert> {
        let est = rec.estimate.as_ref()?;
        let level = self.level_for(est)?;
        Some(Alert {
            id: alert_id(site_id, rec.passage_time_ns, rec.axle_index, rec.side),
            seq: 0,
            level: level.level,
            level_name: level.name.clone(),
            wheel: WheelAddress {
                train_index: rec.train_index,
                axle_index: rec.axle_index,
                side: rec.side,
                vehicle_index: rec.vehicle_index,
                vehicle_id: rec.vehicle_id.clone(),
            },
            passage_time_ns: rec.passage_time_ns,
            speed_mps: rec.speed_mps,
            peak_force_n: est.peak_force_n,
            peak_force_std_n: est.peak_force_std_n,
            load_ratio: est.load_ratio,
            load_ratio_std: est.load_ratio_std,
            load_ratio_interval_95: Some(est.interval_95()),
            peak_force_interval_95_n: Some(est.force_interval_95_n()),
            decided_on: self.basis,
            clipped: est.clipped,
            // 0 when the record has none (an estimate without severity should not occur).
            severity: rec.severity.filter(|s| s.is_finite()).unwrap_or(0.0),
        })
    }
}

/// The unique id of an alert: `<site id>/<passage time ns>/a<axle>/<L|R>`.
///
/// Derived only from what identifies the wheel passage, so the same passage analysed again (a
/// daemon restart, a replay of the same recording) yields the same id and duplicates are
/// recognised. The passage time is the axle's time at the site origin, unique per axle.
pub fn alert_id(site_id: &str, passage_time_ns: i64, axle_index: u32, side: Side) -> String {
    let s = match side {
        Side::Left => 'L',
        Side::Right => 'R',
    };
    format!("{site_id}/{passage_time_ns}/a{axle_index}/{s}")
}

/// Identity of a physical wheel across passages: external vehicle id + axle and side in the
/// vehicle's own frame (see [`crate::identity`], which derives it from the vehicle tags).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct WheelKey {
    /// External vehicle identity (tag reader).
    pub vehicle_id: String,
    /// Axle within the vehicle, 0-based from the vehicle's end 1.
    pub axle_index: u32,
    /// Side in the vehicle's frame: left looking towards end 1.
    pub side: Side,
}

/// Flags that make a record without an impact no reading at all: the detector could not have
/// seen an impact, so "no impact" says nothing about the wheel.
const NOT_A_READING: [FlagCode; 5] = [
    FlagCode::ChannelDead,
    FlagCode::Saturated,
    FlagCode::Gap,
    FlagCode::TrainStopped,
    FlagCode::DetectorUnfit,
];

/// Whether a record is a reading of its wheel: it has an estimate, or it saw no impact while
/// the detector could see one (a clean reading, what closes a case).
pub fn is_reading(rec: &WheelRecord) -> bool {
    rec.estimate.is_some()
        || (!rec.impact_detected && !rec.flags.iter().any(|f| NOT_A_READING.contains(&f.code)))
}

/// The trend of one wheel across passages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WheelTrend {
    /// Readings seen: passages with an estimate, or clean (no impact, detector able to see one).
    pub readings: u64,
    /// Per configured level (index = level - 1): readings at or above that level.
    pub counts_at_or_above: Vec<u64>,
    /// Per configured level: passage time of the first reading at or above it, ns.
    pub first_exceedance_ns: Vec<Option<i64>>,
    /// A case is open: the wheel reached a level and has not had enough clean readings since.
    pub open: bool,
    /// Highest level reached since the case opened (0 when none).
    pub case_max_level: u8,
    /// Consecutive clean readings (no level reached) since the last exceedance.
    pub clean_run: u32,
    /// Passage time of the last reading, ns.
    pub last_passage_ns: i64,
}

/// What a reading did to a wheel's case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CaseChange {
    /// Nothing changed state.
    None,
    /// This reading opened a case.
    Opened,
    /// This reading closed the case (enough clean readings in a row).
    Closed,
}

/// Per-wheel history across passages, keyed by [`WheelKey`].
///
/// Auto-close follows WILD (peers.md): a case closes itself after `close_after_clean` readings
/// in a row that reach no configured level (WILD: 3 readings with dynamic < 20 kips and
/// ratio < 2). A reading that reaches a level resets the clean run.
#[derive(Debug, Clone, Default)]
pub struct WheelHistory {
    n_levels: usize,
    close_after_clean: u32,
    wheels: HashMap<WheelKey, WheelTrend>,
}

/// Clean readings in a row that close a case, as WILD does.
pub const DEFAULT_CLOSE_AFTER_CLEAN: u32 = 3;

impl WheelHistory {
    /// An empty history for `n_levels` configured levels.
    pub fn new(n_levels: usize, close_after_clean: u32) -> Self {
        Self {
            n_levels,
            close_after_clean: close_after_clean.max(1),
            wheels: HashMap::new(),
        }
    }

    /// Records one reading of the wheel `key`: `level` is the level reached (from
    /// [`AlertPolicy::level_for`]). Returns `None` when the record is no reading (see
    /// [`is_reading`]) or when this wheel already has a reading at this passage time or later:
    /// a restart that reprocesses a passage counts it once.
    pub fn observe(
        &mut self,
        key: &WheelKey,
        rec: &WheelRecord,
        level: Option<u8>,
    ) -> Option<CaseChange> {
        if !is_reading(rec) {
            return None;
        }
        let n = self.n_levels;
        let t = self
            .wheels
            .entry(key.clone())
            .or_insert_with(|| WheelTrend {
                readings: 0,
                counts_at_or_above: vec![0; n],
                first_exceedance_ns: vec![None; n],
                open: false,
                case_max_level: 0,
                clean_run: 0,
                last_passage_ns: i64::MIN,
            });
        if rec.passage_time_ns <= t.last_passage_ns {
            return None;
        }
        t.readings += 1;
        t.last_passage_ns = rec.passage_time_ns;
        let mut change = CaseChange::None;
        match level {
            Some(lv) if lv >= 1 => {
                let top = (lv as usize).min(n);
                for i in 0..top {
                    t.counts_at_or_above[i] += 1;
                    t.first_exceedance_ns[i].get_or_insert(rec.passage_time_ns);
                }
                t.clean_run = 0;
                if !t.open {
                    t.open = true;
                    t.case_max_level = 0;
                    change = CaseChange::Opened;
                }
                t.case_max_level = t.case_max_level.max(lv);
            }
            _ => {
                if t.open {
                    t.clean_run += 1;
                    if t.clean_run >= self.close_after_clean {
                        t.open = false;
                        t.clean_run = 0;
                        t.case_max_level = 0;
                        change = CaseChange::Closed;
                    }
                }
            }
        }
        Some(change)
    }

    /// The trend of one wheel.
    pub fn get(&self, key: &WheelKey) -> Option<&WheelTrend> {
        self.wheels.get(key)
    }

    /// All wheels with an open case, sorted by key.
    pub fn open_cases(&self) -> Vec<(&WheelKey, &WheelTrend)> {
        let mut v: Vec<_> = self.wheels.iter().filter(|(_, t)| t.open).collect();
        v.sort_by(|a, b| a.0.cmp(b.0));
        v
    }

    /// Every wheel and its trend, sorted by key: what to save (e.g. as JSON) to keep the
    /// history across daemon restarts.
    pub fn entries(&self) -> Vec<(WheelKey, WheelTrend)> {
        let mut v: Vec<_> = self
            .wheels
            .iter()
            .map(|(k, t)| (k.clone(), t.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// A history restored from saved [`WheelHistory::entries`]. Trends saved with a different
    /// number of levels are padded or cut to `n_levels`.
    pub fn from_entries(
        n_levels: usize,
        close_after_clean: u32,
        entries: impl IntoIterator<Item = (WheelKey, WheelTrend)>,
    ) -> Self {
        let mut h = Self::new(n_levels, close_after_clean);
        for (k, mut t) in entries {
            t.counts_at_or_above.resize(n_levels, 0);
            t.first_exceedance_ns.resize(n_levels, None);
            h.wheels.insert(k, t);
        }
        h
    }

    /// Loads a history saved by [`WheelHistory::save`]; a missing file is an empty history.
    pub fn load(
        path: &Path,
        n_levels: usize,
        close_after_clean: u32,
    ) -> Result<Self, HistoryError> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(Self::new(n_levels, close_after_clean))
            }
            Err(source) => {
                return Err(HistoryError::Io {
                    path: path.to_path_buf(),
                    op: "read",
                    source,
                })
            }
        };
        let file: HistoryFile = serde_json::from_str(&text).map_err(|e| HistoryError::Corrupt {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        if file.format_version != HISTORY_FORMAT_VERSION {
            return Err(HistoryError::Corrupt {
                path: path.to_path_buf(),
                reason: format!(
                    "format_version {}, this build reads {HISTORY_FORMAT_VERSION}",
                    file.format_version
                ),
            });
        }
        Ok(Self::from_entries(
            n_levels,
            close_after_clean,
            file.wheels.into_iter().map(|w| (w.key, w.trend)),
        ))
    }

    /// Saves the history as JSON, crash-safe: written to a temporary file, fsync'ed, renamed
    /// over `path`, directory fsync'ed. A crash leaves the old or the new file, never a torn one.
    pub fn save(&self, path: &Path) -> Result<(), HistoryError> {
        use std::io::Write;
        let io = |op: &'static str, p: &Path| {
            let p = p.to_path_buf();
            move |source| HistoryError::Io {
                path: p,
                op,
                source,
            }
        };
        let file = HistoryFile {
            format_version: HISTORY_FORMAT_VERSION,
            wheels: self
                .entries()
                .into_iter()
                .map(|(key, trend)| SavedWheel { key, trend })
                .collect(),
        };
        let text = serde_json::to_vec_pretty(&file).map_err(|e| HistoryError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("cannot encode: {e}"),
        })?;
        let tmp = path.with_extension("json.tmp");
        let mut f = std::fs::File::create(&tmp).map_err(io("create", &tmp))?;
        f.write_all(&text).map_err(io("write", &tmp))?;
        f.sync_all().map_err(io("fsync", &tmp))?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(io("rename into place", path))?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::File::open(dir)
                .and_then(|d| d.sync_all())
                .map_err(io("fsync directory", dir))?;
        }
        Ok(())
    }

    /// Number of wheels known.
    pub fn len(&self) -> usize {
        self.wheels.len()
    }

    /// No wheel known yet.
    pub fn is_empty(&self) -> bool {
        self.wheels.is_empty()
    }
}

/// Version of the saved history file.
pub const HISTORY_FORMAT_VERSION: u32 = 1;

/// The saved history: `wheel-history.json` in the journal directory.
#[derive(Debug, Serialize, Deserialize)]
struct HistoryFile {
    format_version: u32,
    wheels: Vec<SavedWheel>,
}

#[derive(Debug, Serialize, Deserialize)]
struct SavedWheel {
    #[serde(flatten)]
    key: WheelKey,
    #[serde(flatten)]
    trend: WheelTrend,
}

/// Errors loading or saving the per-wheel history.
#[derive(Debug, thiserror::Error)]
pub enum HistoryError {
    /// A file-system operation failed.
    #[error("wheel history: cannot {op} {path}: {source}")]
    Io {
        /// The file or directory.
        path: std::path::PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a history this build reads.
    #[error(
        "wheel history: {path} is not a valid history ({reason}); move it aside to start a new one"
    )]
    Corrupt {
        /// The file.
        path: std::path::PathBuf,
        /// What was wrong.
        reason: String,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    fn levels() -> Vec<AlertLevel> {
        // The example site's levels (config/site-example.toml).
        vec![
            AlertLevel {
                level: 1,
                name: "advisory".into(),
                peak_force_n: Some(200e3),
                load_ratio: Some(2.7),
            },
            AlertLevel {
                level: 2,
                name: "alarm".into(),
                peak_force_n: Some(350e3),
                load_ratio: Some(3.0),
            },
            AlertLevel {
                level: 3,
                name: "critical".into(),
                peak_force_n: Some(400e3),
                load_ratio: None,
            },
        ]
    }

    fn rec(force_n: f64, ratio: f64, vehicle: Option<&str>, t_ns: i64) -> WheelRecord {
        WheelRecord {
            train_index: 4,
            axle_index: 7,
            side: Side::Right,
            bogie_index: None,
            vehicle_index: Some(1),
            vehicle_id: vehicle.map(str::to_string),
            speed_mps: 22.0,
            passage_time_ns: t_ns,
            direction: None,
            impact_detected: true,
            impact_time_ns: Some(t_ns + 5),
            impact_position_m: Some(1.2),
            features: None,
            sensor_features: Vec::new(),
            corrected_features: None,
            severity: Some(12.5),
            static_load_est_n: None,
            static_load_ext_n: None,
            strike_force_n: None,
            strike_unloading_n: None,
            estimate: Some(WheelEstimate {
                load_ratio: ratio,
                load_ratio_std: 0.1,
                peak_force_n: force_n,
                peak_force_std_n: 10e3,
                static_load_n: force_n / ratio,
                out_of_domain: false,
                clipped: false,
                load_ratio_interval_95: Some([ratio - 0.2, ratio + 0.3]),
                peak_force_interval_95_n: Some([force_n * 0.9, force_n * 1.15]),
            }),
            flags: vec![],
        }
    }

    /// Naive reference: level = number of levels whose force or ratio threshold is reached,
    /// taking the highest index reached.
    fn naive_level(force_n: f64, ratio: f64) -> Option<u8> {
        let mut best = None;
        for l in levels() {
            let f = l.peak_force_n.map(|t| force_n >= t).unwrap_or(false);
            let r = l.load_ratio.map(|t| ratio >= t).unwrap_or(false);
            if f || r {
                best = Some(l.level);
            }
        }
        best
    }

    #[test]
    fn level_matches_naive_reference_on_grid() {
        let p = AlertPolicy::new(levels());
        for fi in 0..60 {
            for ri in 0..40 {
                let f = fi as f64 * 10e3;
                let r = 1.0 + ri as f64 * 0.075;
                let got = p
                    .level_for(&rec(f, r, None, 0).estimate.unwrap())
                    .map(|l| l.level);
                assert_eq!(got, naive_level(f, r), "force {f} ratio {r}");
            }
        }
    }

    #[test]
    fn thresholds_are_inclusive_and_or_combined() {
        let p = AlertPolicy::new(levels());
        let lv = |f, r| {
            p.level_for(&rec(f, r, None, 0).estimate.unwrap())
                .map(|l| l.level)
        };
        assert_eq!(lv(199_999.0, 1.5), None);
        assert_eq!(lv(200e3, 1.5), Some(1));
        assert_eq!(lv(100e3, 3.0), Some(2), "ratio alone reaches the alarm");
        assert_eq!(
            lv(400e3, 1.2),
            Some(3),
            "force alone reaches critical (no ratio threshold)"
        );
        assert_eq!(lv(f64::NAN, f64::NAN), None);
    }

    #[test]
    fn interval_ends_decide_when_configured() {
        // rec(): ratio interval [r - 0.2, r + 0.3], force interval [0.9 f, 1.15 f].
        let mut p = AlertPolicy::new(levels());
        let e = rec(360e3, 2.6, None, 0).estimate.unwrap();
        let lv = |p: &AlertPolicy| p.level_for(&e).map(|l| l.level);
        assert_eq!(lv(&p), Some(2), "estimate: 360 kN reaches the alarm");
        p.basis = AlertBasis::Lower95; // 324 kN, ratio 2.4: only the advisory
        assert_eq!(lv(&p), Some(1));
        p.basis = AlertBasis::Upper95; // 414 kN: critical
        assert_eq!(lv(&p), Some(3));
        // By ratio alone: 2.75 reaches the advisory; its lower end 2.55 does not.
        let e2 = rec(100e3, 2.75, None, 0).estimate.unwrap();
        p.basis = AlertBasis::Estimate;
        assert_eq!(p.level_for(&e2).map(|l| l.level), Some(1));
        p.basis = AlertBasis::Lower95;
        assert_eq!(p.level_for(&e2).map(|l| l.level), None);
        // The stored interval decides (upper end 414 kN: critical); an estimate without one
        // falls back to mean + 1.96 std (379.6 kN: the alarm).
        let mut e3 = e;
        e3.peak_force_interval_95_n = None;
        e3.load_ratio_interval_95 = None;
        p.basis = AlertBasis::Upper95; // 360 + 19.6 kN: alarm, not critical
        assert_eq!(p.level_for(&e3).map(|l| l.level), Some(2));
        assert_eq!(p.level_for(&e).map(|l| l.level), Some(3));
        // The alert says what decided it and carries both intervals.
        let mut r = rec(360e3, 2.6, None, 0);
        p.basis = AlertBasis::Lower95;
        let a = p.evaluate("s", &r).unwrap();
        assert_eq!((a.level, a.decided_on), (1, AlertBasis::Lower95));
        assert_eq!(a.load_ratio_interval_95, Some([2.6 - 0.2, 2.6 + 0.3]));
        assert_eq!(
            a.peak_force_interval_95_n,
            Some([360e3 * 0.9, 360e3 * 1.15])
        );
        r.estimate.as_mut().unwrap().peak_force_n = f64::NAN;
        r.estimate.as_mut().unwrap().peak_force_interval_95_n = None;
        r.estimate.as_mut().unwrap().load_ratio_interval_95 = None;
        r.estimate.as_mut().unwrap().load_ratio = 1.2;
        assert!(
            p.evaluate("s", &r).is_none(),
            "non-finite force, low ratio: no level"
        );
    }

    #[test]
    fn a_clipped_estimate_is_decided_on_its_values_and_has_no_upper_end() {
        // Every sensor of the rail clipped: 210 kN / ratio 1.5 is what the strike was at least.
        let mut r = rec(210e3, 1.5, None, 0);
        r.estimate.as_mut().unwrap().clipped = true;
        let mut p = AlertPolicy::new(levels());
        let a = p.evaluate("s", &r).expect("the advisory");
        assert_eq!(a.level, 1, "decided on the bound itself");
        assert!(a.clipped);
        p.basis = AlertBasis::Lower95; // 189 kN, ratio 1.3: no level
        assert!(p.evaluate("s", &r).is_none());
        // The interval's upper end bounds nothing: an operator who wants no missed alert gets
        // the highest level.
        p.basis = AlertBasis::Upper95;
        let a = p.evaluate("s", &r).expect("the highest level");
        assert_eq!(a.level, 3);
        assert!(a.clipped);
        r.estimate.as_mut().unwrap().clipped = false;
        let a = p.evaluate("s", &r).expect("241.5 kN: the advisory");
        assert_eq!(a.level, 1);
        assert!(!a.clipped);
    }

    #[test]
    fn alert_carries_wheel_estimate_and_stable_id() {
        let p = AlertPolicy::new(levels());
        let r = rec(
            360e3,
            2.0,
            Some("WAG 31 80 665 1234-5"),
            1_700_000_000_123_456_789,
        );
        let a = p.evaluate("site-A", &r).expect("alarm level");
        assert_eq!(a.level, 2);
        assert_eq!(a.level_name, "alarm");
        assert_eq!(a.id, "site-A/1700000000123456789/a7/R");
        assert_eq!(a.peak_force_std_n, 10e3);
        assert_eq!(a.wheel.vehicle_id.as_deref(), Some("WAG 31 80 665 1234-5"));
        // Same passage analysed again: same id.
        assert_eq!(p.evaluate("site-A", &r.clone()).unwrap().id, a.id);
        let mut r2 = r.clone();
        r2.side = Side::Left;
        assert_ne!(p.evaluate("site-A", &r2).unwrap().id, a.id);
        let mut r3 = r;
        r3.estimate = None;
        assert!(p.evaluate("site-A", &r3).is_none(), "no estimate, no alert");
    }

    #[test]
    fn history_counts_first_exceedance_and_auto_close() {
        let p = AlertPolicy::new(levels());
        let mut h = WheelHistory::new(3, DEFAULT_CLOSE_AFTER_CLEAN);
        let seq = [
            (100e3, 1.2, None, CaseChange::None),
            (210e3, 1.5, Some(1), CaseChange::Opened),
            (360e3, 1.5, Some(2), CaseChange::None),
            (100e3, 1.2, None, CaseChange::None),
            (100e3, 1.2, None, CaseChange::None),
            (220e3, 1.2, Some(1), CaseChange::None), // resets the clean run
            (100e3, 1.2, None, CaseChange::None),
            (100e3, 1.2, None, CaseChange::None),
            (100e3, 1.2, None, CaseChange::Closed),
            (100e3, 1.2, None, CaseChange::None),
        ];
        let key = WheelKey {
            vehicle_id: "V1".into(),
            axle_index: 3,
            side: Side::Right,
        };
        for (i, (f, r, want_level, want_change)) in seq.iter().enumerate() {
            let rc = rec(*f, *r, Some("V1"), 1000 * i as i64);
            let lv = p.level_for(rc.estimate.as_ref().unwrap()).map(|l| l.level);
            assert_eq!(lv, *want_level, "reading {i}");
            let ch = h.observe(&key, &rc, lv).expect("a reading");
            assert_eq!(ch, *want_change, "reading {i}");
            // The same passage again (a restart reprocessing it) is not a second reading.
            assert_eq!(h.observe(&key, &rc, lv), None, "reading {i} repeated");
        }
        let t = h.get(&key).unwrap();
        assert_eq!(t.readings, 10);
        assert_eq!(t.counts_at_or_above, vec![3, 1, 0]);
        assert_eq!(t.first_exceedance_ns, vec![Some(1000), Some(2000), None]);
        assert!(!t.open);
        assert!(h.open_cases().is_empty());
        // Saved and restored through JSON, the history is the same.
        let json = serde_json::to_string(&h.entries()).unwrap();
        let back: Vec<(WheelKey, WheelTrend)> = serde_json::from_str(&json).unwrap();
        let h2 = WheelHistory::from_entries(3, DEFAULT_CLOSE_AFTER_CLEAN, back);
        assert_eq!(h2.entries(), h.entries());
    }

    #[test]
    fn clean_and_withheld_records_as_readings() {
        let mut h = WheelHistory::new(3, 3);
        let key = WheelKey {
            vehicle_id: "V".into(),
            axle_index: 0,
            side: Side::Left,
        };
        // No impact, no estimate, detector able to see: a clean reading.
        let mut clean = rec(0.0, 1.0, Some("V"), 10);
        clean.estimate = None;
        clean.impact_detected = false;
        assert_eq!(h.observe(&key, &clean, None), Some(CaseChange::None));
        // An impact without an estimate (no model) says nothing either way.
        let mut unknown = rec(0.0, 1.0, Some("V"), 20);
        unknown.estimate = None;
        assert_eq!(h.observe(&key, &unknown, None), None);
        // No impact while a channel was dead: not a reading.
        let mut blind = clean.clone();
        blind.passage_time_ns = 30;
        blind.flags.push(flatd_types::QualityFlag {
            code: FlagCode::ChannelDead,
            channel: Some(2),
            detail: String::new(),
        });
        assert_eq!(h.observe(&key, &blind, None), None);
        assert_eq!(h.get(&key).unwrap().readings, 1);
    }

    #[test]
    fn history_survives_save_and_load() {
        let dir = std::env::temp_dir().join(format!("flatd-history-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("wheel-history.json");
        let _ = std::fs::remove_file(&path);
        let empty = WheelHistory::load(&path, 3, 3).unwrap();
        assert!(empty.is_empty(), "a missing file is an empty history");
        let mut h = WheelHistory::new(3, 3);
        let key = WheelKey {
            vehicle_id: "V".into(),
            axle_index: 2,
            side: Side::Right,
        };
        let r1 = rec(360e3, 2.0, Some("V"), 100);
        let r2 = rec(100e3, 1.2, Some("V"), 200);
        h.observe(&key, &r1, Some(2));
        h.save(&path).unwrap();
        let mut back = WheelHistory::load(&path, 3, 3).unwrap();
        assert_eq!(back.entries(), h.entries());
        // After the "restart": the old passage is not counted again, a new one is.
        assert_eq!(back.observe(&key, &r1, Some(2)), None);
        assert_eq!(back.observe(&key, &r2, None), Some(CaseChange::None));
        let t = back.get(&key).unwrap();
        assert_eq!(
            (t.readings, t.counts_at_or_above.clone()),
            (2, vec![1, 1, 0])
        );
        std::fs::write(&path, "{not json").unwrap();
        assert!(matches!(
            WheelHistory::load(&path, 3, 3),
            Err(HistoryError::Corrupt { .. })
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
