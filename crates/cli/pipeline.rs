//! The one pipeline that `flatd run` and `flatd replay` share: sample blocks through the DSP,
//! vehicle identity from external tags, the Gaussian process and the alert policy, giving one
//! output per wheel. Pure: no clocks, no I/O; the callers own sources and sinks.

use std::path::{Path, PathBuf};

use anyhow::Context;
use flatd_bus::{identify, tags_for_train, AlertPolicy, Identified, WheelKey, TAG_WINDOW_NS};
use flatd_dsp::{Analyzer, AnalyzerOptions, CorrectionTable};
use flatd_model::GpModel;
use flatd_types::{
    Alert, AlertLevel, FlagCode, QualityFlag, SampleBlock, Site, VehicleTag, WheelRecord,
};

/// One wheel's result: its record (with the estimate when one could be made) and the alert it
/// raises, if any.
#[derive(Debug, Clone)]
pub struct WheelOutput {
    /// The record.
    pub record: WheelRecord,
    /// The alert, with `seq` 0 until a journal assigns one.
    pub alert: Option<Alert>,
    /// The wheel's identity across passages (vehicle id, axle and side in the vehicle), when
    /// the vehicle tags identified its vehicle.
    pub key: Option<WheelKey>,
}

/// What vehicle identity did for one train passage, for logs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IdentityNote {
    /// Train index.
    pub train_index: u32,
    /// The outcome.
    pub outcome: Identified,
}

/// Where the corrections and model came from, for logs and reports.
#[derive(Debug, Clone, Default)]
pub struct Provenance {
    /// Correction table file used, if any.
    pub corrections: Option<PathBuf>,
    /// Model file used, if any.
    pub model: Option<PathBuf>,
    /// Why a file was not used.
    pub warnings: Vec<String>,
}

/// The shared pipeline.
pub struct Pipeline {
    site: Site,
    analyzer: Analyzer,
    model: Option<GpModel>,
    policy: AlertPolicy,
    /// Vehicle tags not yet used; `None` until the first tag arrives (no tag input: records
    /// carry no vehicle id and no flag).
    tags: Option<Vec<VehicleTag>>,
    /// Released records of a train still passing, held for its vehicle identity (with tags).
    held: Vec<WheelRecord>,
    notes: Vec<IdentityNote>,
}

impl Pipeline {
    /// Builds the pipeline: plans the DSP, loads nothing itself.
    pub fn new(
        site: &Site,
        corrections: Option<CorrectionTable>,
        model: Option<GpModel>,
    ) -> anyhow::Result<Self> {
        // Bogie release: at low speed a train's leading bogies are reported while the rest is
        // still passing (alert latency), not when the whole train is over.
        let opts = AnalyzerOptions {
            release_bogies: true,
            ..AnalyzerOptions::default()
        };
        let analyzer =
            Analyzer::with_options(site, corrections, opts).context("planning the DSP")?;
        Ok(Self {
            site: site.clone(),
            analyzer,
            model,
            policy: AlertPolicy::new(site.alert_levels.clone()),
            tags: None,
            held: Vec::new(),
            notes: Vec::new(),
        })
    }

    /// Replaces the alert levels (SIGHUP reload).
    pub fn set_levels(&mut self, levels: Vec<AlertLevel>) {
        self.policy = AlertPolicy::new(levels);
    }

    /// Adds vehicle tags as the tag reader delivered them (any order). From the first tag on,
    /// every completed passage is matched to its tags; see [`flatd_bus::identity`].
    pub fn push_tags(&mut self, tags: impl IntoIterator<Item = VehicleTag>) {
        let mut tags = tags.into_iter().peekable();
        if tags.peek().is_none() {
            return;
        }
        self.tags.get_or_insert_with(Vec::new).extend(tags);
    }

    /// What vehicle identity did for the passages completed since the last call.
    pub fn take_identity_notes(&mut self) -> Vec<IdentityNote> {
        std::mem::take(&mut self.notes)
    }

    /// Feeds one block; returns the wheels of passages that completed.
    pub fn push(&mut self, block: &SampleBlock) -> Vec<WheelOutput> {
        let recs = self.analyzer.push(block);
        self.complete(recs)
    }

    /// End of stream: analyses the passage in progress.
    pub fn finish(&mut self) -> Vec<WheelOutput> {
        let recs = self.analyzer.finish();
        self.complete(recs)
    }

    fn complete(&mut self, recs: Vec<WheelRecord>) -> Vec<WheelOutput> {
        let mut recs = recs;
        if self.tags.is_some() {
            // Vehicle identity needs the whole train (its tag count against its vehicles): the
            // records of a train still passing wait for its end.
            self.held.extend(recs);
            let open = self.analyzer.open_train();
            let split = self
                .held
                .iter()
                .position(|r| Some(r.train_index) == open)
                .unwrap_or(self.held.len());
            recs = self.held.drain(..split).collect();
        }
        let mut keys = vec![None; recs.len()];
        if let Some(tags) = self.tags.as_mut() {
            // One passage at a time: records of a train are contiguous.
            let mut start = 0;
            while start < recs.len() {
                let train = recs[start].train_index;
                let end = start
                    + recs[start..]
                        .iter()
                        .take_while(|r| r.train_index == train)
                        .count();
                let group = &mut recs[start..end];
                let first = group.iter().map(|r| r.passage_time_ns).min().unwrap_or(0);
                let last = group.iter().map(|r| r.passage_time_ns).max().unwrap_or(0);
                let mine = tags_for_train(tags, first, last);
                let (outcome, k) = identify(group, &mine);
                keys[start..end].clone_from_slice(&k);
                self.notes.push(IdentityNote {
                    train_index: train,
                    outcome,
                });
                // Tags up to this train's window are used or stale: memory stays bounded.
                let hi = last.saturating_add(TAG_WINDOW_NS);
                tags.retain(|t| t.time_ns > hi);
                start = end;
            }
        }
        recs.into_iter()
            .zip(keys)
            .map(|(mut record, key)| {
                if let Some(model) = &self.model {
                    estimate(model, &self.site, &mut record);
                }
                let alert = self.policy.evaluate(&self.site.id, &record);
                WheelOutput { record, alert, key }
            })
            .collect()
    }
}

/// Fills the record's estimate from the model ([`GpModel::estimate_wheel`]: withheld by a
/// quality flag or without a detected impact); marks out-of-domain inputs with a flag.
fn estimate(model: &GpModel, site: &Site, record: &mut WheelRecord) {
    if let Some(est) = model.estimate_wheel(record, site.vehicle.static_load_n) {
        if est.out_of_domain && !record.flags.iter().any(|f| f.code == FlagCode::OutOfDomain) {
            record.flags.push(QualityFlag {
                code: FlagCode::OutOfDomain,
                channel: None,
                detail: "features outside the model's training domain".into(),
            });
        }
        record.estimate = Some(est);
    }
}

/// Directory of shipped models: `$FLATD_MODELS_DIR`, else `models/` of the source tree flatd
/// was built from.
pub fn models_dir() -> PathBuf {
    std::env::var_os("FLATD_MODELS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("models"))
}

/// Loads the correction table and model for `site`: explicit paths first, then the site file's,
/// then the shipped ones in [`models_dir`] — a shipped file is used only when its provenance
/// matches the site (same site hash); otherwise the pipeline runs without it and says so.
pub fn load_artifacts(
    site: &Site,
    corrections: Option<&Path>,
    model: Option<&Path>,
) -> anyhow::Result<(Option<CorrectionTable>, Option<GpModel>, Provenance)> {
    let mut prov = Provenance::default();
    let dir = models_dir();

    let corr_path = corrections
        .map(Path::to_path_buf)
        .or_else(|| site.corrections_file.clone())
        .or_else(|| Some(dir.join("corrections.json")).filter(|p| p.exists()));
    let mut table = None;
    if let Some(p) = corr_path {
        let text = std::fs::read_to_string(&p)
            .with_context(|| format!("{}: cannot read correction table", p.display()))?;
        let t = CorrectionTable::from_json(&text).with_context(|| format!("{}", p.display()))?;
        match t.check_site(site) {
            Ok(()) => {
                prov.corrections = Some(p);
                table = Some(t);
            }
            Err(e) if corrections.is_none() => {
                prov.warnings
                    .push(format!("{}: not used: {e}", p.display()));
            }
            Err(e) => return Err(e).with_context(|| format!("{}", p.display())),
        }
    }

    let model_path = model
        .map(Path::to_path_buf)
        .or_else(|| site.output.model.clone())
        .or_else(|| Some(dir.join("load-ratio-gp.json")).filter(|p| p.exists()));
    let mut gp = None;
    if let Some(p) = model_path {
        let m = GpModel::load(&p).with_context(|| format!("{}: cannot load model", p.display()))?;
        let hash = &m.file().provenance.site_hash;
        if hash.is_empty() || *hash == site.hash || model.is_some() {
            prov.model = Some(p);
            gp = Some(m);
        } else {
            prov.warnings.push(format!(
                "{}: not used: trained for site hash {}…, this site is {}…",
                p.display(),
                &hash[..hash.len().min(12)],
                &site.hash[..12]
            ));
        }
    }
    if table.is_none() && gp.is_some() {
        prov.warnings
            .push("no correction table: the model's corrected-feature inputs are missing".into());
    }
    Ok((table, gp, prov))
}
