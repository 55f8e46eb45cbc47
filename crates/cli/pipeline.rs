//! The one pipeline that `flatd run` and `flatd replay` share: sample blocks through the DSP,
//! vehicle identity from external tags, the Gaussian process and the alert policy, giving one
//! output per wheel. Pure: no clocks, no I/O; the callers own sources and sinks.

use std::path::{Path, PathBuf};

use anyhow::Context;
use flatd_bus::{
    identify, identify_wheel, tags_for_train, AlertPolicy, Identified, WheelKey, TAG_WINDOW_NS,
};
use flatd_dsp::{Analyzer, AnalyzerOptions, CorrectionTable};
use flatd_model::GpModel;
use flatd_types::{Alert, FlagCode, QualityFlag, SampleBlock, Site, VehicleTag, WheelRecord};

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
    /// Model on an external static load used for the wheels whose tag gave one, if any.
    pub external_load_model: Option<PathBuf>,
    /// Why a file was not used.
    pub warnings: Vec<String>,
}

/// The shared pipeline.
pub struct Pipeline {
    site: Site,
    analyzer: Analyzer,
    model: Option<GpModel>,
    /// The model on an external static load (`external_load_n`), for the wheels whose
    /// vehicle tag gave one (`WheelRecord::static_load_ext_n`); the others get `model`.
    external_load_model: Option<GpModel>,
    policy: AlertPolicy,
    /// Vehicle tags not yet used; `None` until the first tag arrives (no tag input: records
    /// carry no vehicle id and no flag).
    tags: Option<Vec<VehicleTag>>,
    /// Released records waiting for their vehicle's tag, or for their train's end (with tags).
    held: Vec<WheelRecord>,
    /// The train still passing whose wheels went out vehicle by vehicle (with tags).
    open_identity: Option<OpenIdentity>,
    notes: Vec<IdentityNote>,
}

/// A train whose wheels are identified vehicle by vehicle while it passes (bogie release with
/// tags): tag k names DSP vehicle k as soon as both are in; the whole-train rule (tag count
/// against vehicle count) is checked when the train is over.
struct OpenIdentity {
    train: u32,
    /// Earliest axle passage of the train, ns.
    first_ns: i64,
    /// Its wheels published so far, with the ids they got.
    published: Vec<WheelRecord>,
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
        let mut analyzer =
            Analyzer::with_options(site, corrections, opts).context("planning the DSP")?;
        // The strike-force deconvolution with the site's FE track (the model's
        // `ln_strike_force` input): built and factorised once, here.
        flatd_offline::strike::attach(&mut analyzer, site).with_context(|| {
            format!(
                "site `{}`: planning the strike-force deconvolution",
                site.id
            )
        })?;
        Ok(Self {
            site: site.clone(),
            analyzer,
            model,
            external_load_model: None,
            policy: AlertPolicy::for_site(site),
            tags: None,
            held: Vec::new(),
            open_identity: None,
            notes: Vec::new(),
        })
    }

    /// Sets the model on an external static load ([`load_external_load_model`]): a wheel
    /// whose vehicle tag gave its static load is estimated with it, the others with the
    /// accelerometers' model.
    pub fn set_external_load_model(&mut self, model: Option<GpModel>) {
        self.external_load_model = model;
    }

    /// Replaces the alert levels and what they are decided on (SIGHUP reload).
    pub fn set_policy(&mut self, policy: AlertPolicy) {
        self.policy = policy;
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
        let Some(tags) = self.tags.as_mut() else {
            let keyed = recs.into_iter().map(|r| (r, None)).collect();
            return self.outputs(keyed);
        };
        self.held.extend(recs);
        let open = self.analyzer.open_train();
        let mut keyed: Vec<(WheelRecord, Option<WheelKey>)> = Vec::new();
        // Trains that are over: the whole-train rule. Records of a train are contiguous.
        let split = self
            .held
            .iter()
            .position(|r| Some(r.train_index) == open)
            .unwrap_or(self.held.len());
        let mut closed: Vec<WheelRecord> = self.held.drain(..split).collect();
        // A train published vehicle by vehicle that is over with nothing left to publish still
        // gets its whole-train check.
        if let Some(o) = self.open_identity.take() {
            if Some(o.train) != open && !closed.iter().any(|r| r.train_index == o.train) {
                identify_closed(tags, &mut self.notes, o.train, o.published, Vec::new());
            } else {
                self.open_identity = Some(o);
            }
        }
        while !closed.is_empty() {
            let train = closed[0].train_index;
            let n = closed.iter().take_while(|r| r.train_index == train).count();
            let rest = closed.split_off(n);
            let published = match self.open_identity.take() {
                Some(o) if o.train == train => o.published,
                other => {
                    self.open_identity = other;
                    Vec::new()
                }
            };
            keyed.extend(identify_closed(
                tags,
                &mut self.notes,
                train,
                published,
                closed,
            ));
            closed = rest;
        }
        // The train still passing: a wheel goes out once its vehicle's tag is in.
        if let Some(train) = open.filter(|_| !self.held.is_empty()) {
            let mut st = match self.open_identity.take() {
                Some(o) if o.train == train => o,
                _ => OpenIdentity {
                    train,
                    first_ns: i64::MAX,
                    published: Vec::new(),
                },
            };
            for r in &self.held {
                st.first_ns = st.first_ns.min(r.passage_time_ns);
            }
            let mine = tags_for_train(tags, st.first_ns, i64::MAX / 4);
            let held = std::mem::take(&mut self.held);
            let first_axle = |v: u32, held: &[WheelRecord], st: &OpenIdentity| {
                st.published
                    .iter()
                    .chain(held)
                    .filter(|r| r.vehicle_index == Some(v))
                    .map(|r| r.axle_index)
                    .min()
            };
            let mut keep = Vec::new();
            for mut r in held.iter().cloned() {
                let tag = r.vehicle_index.and_then(|v| mine.get(v as usize));
                let first = r.vehicle_index.and_then(|v| first_axle(v, &held, &st));
                match (tag, first) {
                    (Some(tag), Some(first)) => {
                        // The train-wide grouping makes vehicles of two 2-axle bogies.
                        let key = identify_wheel(&mut r, tag, first, first + 3);
                        st.published.push(r.clone());
                        keyed.push((r, Some(key)));
                    }
                    _ => keep.push(r),
                }
            }
            self.held = keep;
            self.open_identity = Some(st);
        }
        self.outputs(keyed)
    }

    fn outputs(&self, keyed: Vec<(WheelRecord, Option<WheelKey>)>) -> Vec<WheelOutput> {
        keyed
            .into_iter()
            .map(|(mut record, key)| {
                let model = match &self.external_load_model {
                    Some(m) if record.static_load_ext_n.is_some() => Some(m),
                    _ => self.model.as_ref(),
                };
                if let Some(model) = model {
                    estimate(model, &self.site, &mut record);
                }
                let alert = self.policy.evaluate(&self.site.id, &record);
                WheelOutput { record, alert, key }
            })
            .collect()
    }
}

/// The whole-train rule for a train that is over: `published` are its wheels already out
/// vehicle by vehicle (with the ids tag order gave them), `held` the rest. Returns the held
/// wheels with their ids and keys; notes the outcome, a mismatch when any published id was
/// not the whole train's (those cannot be taken back: the note says how many).
fn identify_closed(
    tags: &mut Vec<VehicleTag>,
    notes: &mut Vec<IdentityNote>,
    train: u32,
    published: Vec<WheelRecord>,
    held: Vec<WheelRecord>,
) -> Vec<(WheelRecord, Option<WheelKey>)> {
    let n_pub = published.len();
    let mut all = published;
    all.extend(held);
    let first = all.iter().map(|r| r.passage_time_ns).min().unwrap_or(0);
    let last = all.iter().map(|r| r.passage_time_ns).max().unwrap_or(0);
    let mine = tags_for_train(tags, first, last);
    let before: Vec<Option<String>> = all[..n_pub].iter().map(|r| r.vehicle_id.clone()).collect();
    let (mut outcome, keys) = identify(&mut all, &mine);
    let differ = before
        .iter()
        .zip(&all[..n_pub])
        .filter(|(b, r)| **b != r.vehicle_id)
        .count();
    if n_pub > 0 && (differ > 0 || matches!(outcome, Identified::Mismatch(_))) {
        let why = match &outcome {
            Identified::Mismatch(m) => m.clone(),
            Identified::Matched { .. } => {
                format!("{differ} published ids differ from the whole train's")
            }
        };
        outcome = Identified::Mismatch(format!(
            "{why}; {n_pub} wheels of this train were published vehicle by vehicle before it was over, with the ids tag order gave them"
        ));
    }
    notes.push(IdentityNote {
        train_index: train,
        outcome,
    });
    // Tags up to this train's window are used or stale: memory stays bounded.
    let hi = last.saturating_add(TAG_WINDOW_NS);
    tags.retain(|t| t.time_ns > hi);
    all.into_iter().zip(keys).skip(n_pub).collect()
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
                "{}: not used: {}",
                p.display(),
                other_site(hash, site)
            ));
        }
    }
    if table.is_none() && gp.is_some() {
        prov.warnings
            .push("no correction table: the model's corrected-feature inputs are missing".into());
    }
    Ok((table, gp, prov))
}

/// Loads the model on an external static load: `explicit`, else the site file's
/// `[output] external_load_model`, else the shipped `load-ratio-gp-ext.json` in
/// [`models_dir`] when its provenance matches the site. A file that does not take the
/// external load is refused (named), as is an explicit or site file that does not load; a
/// shipped one for another site is left out with a warning in `prov`.
pub fn load_external_load_model(
    site: &Site,
    explicit: Option<&Path>,
    prov: &mut Provenance,
) -> anyhow::Result<Option<GpModel>> {
    let named = explicit
        .map(Path::to_path_buf)
        .or_else(|| site.output.external_load_model.clone());
    let Some(p) = named
        .clone()
        .or_else(|| Some(models_dir().join("load-ratio-gp-ext.json")).filter(|p| p.exists()))
    else {
        return Ok(None);
    };
    let m = GpModel::load(&p).with_context(|| format!("{}: cannot load model", p.display()))?;
    anyhow::ensure!(
        m.takes_external_load(),
        "{}: not a model on an external static load (its inputs {} lack external_load_n)",
        p.display(),
        m.inputs()
            .iter()
            .map(|i| i.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let hash = &m.file().provenance.site_hash;
    if hash.is_empty() || *hash == site.hash || explicit.is_some() {
        prov.external_load_model = Some(p);
        Ok(Some(m))
    } else if named.is_some() {
        anyhow::bail!("{}: {}", p.display(), other_site(hash, site))
    } else {
        prov.warnings.push(format!(
            "{}: not used: {}",
            p.display(),
            other_site(hash, site)
        ));
        Ok(None)
    }
}

/// Why a model file is not this site's: the two site hashes, abbreviated.
fn other_site(hash: &str, site: &Site) -> String {
    format!(
        "trained for site hash {}…, this site is {}…",
        &hash[..hash.len().min(12)],
        &site.hash[..12]
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use flatd_types::Side;

    /// The twin's recording of the scenario at `rel` (from the source tree), after `edit`,
    /// with its site.
    fn simulated(
        rel: &str,
        edit: impl FnOnce(&mut flatd_twin::Scenario),
    ) -> (Site, flatd_twin::SimRecording) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
        let mut sc = flatd_twin::Scenario::from_file(&path).expect("scenario");
        let site = sc.load_site().expect("site");
        edit(&mut sc);
        let rec = flatd_twin::simulate(&site, &sc, &|_| {}).expect("simulate");
        (site, rec)
    }

    /// Feeds a twin recording to the pipeline in blocks of 256 samples, each tag when it is
    /// read (`ahead`: every tag before the first block, as from a reader or scale ahead of
    /// the site); returns every wheel with the end time of the block that released it.
    fn feed(
        p: &mut Pipeline,
        rec: &flatd_twin::SimRecording,
        ahead: bool,
    ) -> Vec<(WheelOutput, i64)> {
        let mut tags = rec.vehicle_tags.clone();
        tags.sort_by_key(|t| t.time_ns);
        if ahead {
            p.push_tags(std::mem::take(&mut tags));
        }
        let mut got: Vec<(WheelOutput, i64)> = Vec::new();
        let n = rec.channels[0].len();
        let mut i = 0;
        while i < n {
            let j = (i + 256).min(n);
            let t0 = rec.t0_ns + (i as f64 * 1e9 / rec.fs_hz).round() as i64;
            let t1 = rec.t0_ns + (j as f64 * 1e9 / rec.fs_hz).round() as i64;
            // Tags arrive when they are read.
            let due: Vec<VehicleTag> = tags.iter().filter(|t| t.time_ns < t1).cloned().collect();
            tags.retain(|t| t.time_ns >= t1);
            p.push_tags(due);
            let mut b = SampleBlock::empty(t0, rec.fs_hz);
            for c in 0..6 {
                b.channels[c] = rec.channels[c][i..j].to_vec();
            }
            got.extend(p.push(&b).into_iter().map(|o| (o, t1)));
            i = j;
        }
        got.extend(p.finish().into_iter().map(|o| (o, i64::MAX)));
        got
    }

    /// Faulty input through the product's whole pipeline (bogie release, the FE strike
    /// transfer and the weighing, the shipped corrections and model, alerts): seeded fault
    /// lists of `flatd_dsp::faults` on a synthetic two-car train with a flat. No run may
    /// panic; every record keeps `faults::check_records`' rules, and every estimate and alert
    /// states finite figures. (The DSP's own test, `crates/dsp/tests/faults.rs`, runs without
    /// the track model, so the weighing and the strike deconvolution are only exercised here.)
    #[test]
    fn faulty_input_through_the_whole_pipeline_keeps_every_record_sound() {
        use flatd_dsp::faults::{check_records, decode, faulty_blocks};
        use flatd_dsp::synth::{generate, SynthFlat, SynthNoise, SynthTrain};
        let site =
            Site::from_file(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/site-example.toml"))
                .expect("example site");
        let train = SynthTrain {
            direction: -1,
            ..SynthTrain::two_car(
                15.0,
                3.5,
                vec![SynthFlat {
                    axle: 5,
                    side: Side::Right,
                    circumference_m: 2.8,
                    phase_m: 1.3,
                    peak_mps2: 1500.0,
                }],
            )
        };
        let rec = generate(&site, &[train], SynthNoise::default(), 7.5, 11);
        let (corr, model, _) = load_artifacts(&site, None, None).expect("artifacts");
        assert!(corr.is_some() && model.is_some(), "shipped artifacts");
        let base = Pipeline::new(&site, corr, model).expect("pipeline");
        let fresh = || Pipeline {
            site: base.site.clone(),
            analyzer: base.analyzer.clone(),
            model: base.model.clone(),
            external_load_model: None,
            policy: base.policy.clone(),
            tags: None,
            held: Vec::new(),
            open_identity: None,
            notes: Vec::new(),
        };
        let run = |blocks: &[SampleBlock]| {
            let mut p = fresh();
            let mut out = Vec::new();
            for b in blocks {
                out.extend(p.push(b));
            }
            out.extend(p.finish());
            out
        };
        let sound = |out: &[WheelOutput]| -> Result<(), String> {
            let recs: Vec<WheelRecord> = out.iter().map(|o| o.record.clone()).collect();
            check_records(&recs)?;
            for o in out {
                let r = &o.record;
                if let Some(e) = &r.estimate {
                    let figures = [
                        e.load_ratio,
                        e.load_ratio_std,
                        e.peak_force_n,
                        e.peak_force_std_n,
                    ];
                    if figures.iter().any(|x| !x.is_finite()) || e.load_ratio <= 0.0 {
                        return Err(format!(
                            "axle {} {:?}: estimate {e:?}",
                            r.axle_index, r.side
                        ));
                    }
                }
                if let Some(a) = &o.alert {
                    if !(a.peak_force_n.is_finite() && a.load_ratio.is_finite()) {
                        return Err(format!("axle {} {:?}: alert {a:?}", r.axle_index, r.side));
                    }
                }
            }
            Ok(())
        };
        // The unfaulted recording: every wheel, the flat struck and estimated.
        let clean = run(&rec.blocks(256));
        assert_eq!(
            clean.len(),
            16,
            "{:?}",
            clean.iter().map(|o| &o.record).collect::<Vec<_>>()
        );
        sound(&clean).expect("unfaulted");
        assert!(clean
            .iter()
            .any(|o| o.record.impact_detected && o.record.estimate.is_some()));
        // Seeded bytes (xorshift), decoded as the fuzzer's are.
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let (mut n_records, mut n_estimates) = (0, 0);
        for k in 0..100 {
            let bytes: Vec<u8> = (0..2 + next() % 30).map(|_| next() as u8).collect();
            let (block_len, faults) = decode(&bytes);
            let block_len = if k % 4 == 0 {
                block_len
            } else {
                64 + block_len % 512
            };
            let blocks = faulty_blocks(rec.t0_ns, rec.fs_hz, &rec.channels, block_len, &faults);
            let out = run(&blocks);
            if let Err(e) = sound(&out) {
                panic!(
                    "run {k}, bytes {bytes:?}, block length {block_len}, faults {faults:?}: {e}"
                );
            }
            n_records += out.len();
            n_estimates += out.iter().filter(|o| o.record.estimate.is_some()).count();
        }
        eprintln!("100 faulty runs: {n_records} records, {n_estimates} estimates");
    }

    /// External static loads on the tags (a weigh-in-motion scale): the slow train with every
    /// wheel at its own load, its middle car reversed, running against x, tags carrying the
    /// true loads in each car's own frame (`tag_wheel_loads_rel_std = 0`), all in before the
    /// train (a scale ahead of the site). Every wheel's
    /// record gets back its own load (the frames undone right: a swapped axle or side would
    /// read a neighbour's, 50-400 N away), and the flat wheel is estimated with the shipped
    /// external-load model, its force based on that load. A tag whose loads are for 3 axles
    /// sets none, and says so on the records.
    #[test]
    fn tag_wheel_loads_reach_their_wheels_and_the_external_load_model() {
        let (site, rec) = simulated("tests/scenarios/slow-train.toml", |sc| {
            let t = &mut sc.trains[0];
            t.direction = -1;
            // From +x the leading wheel's signal starts earlier: start the train later.
            t.t_origin_s += 1.0;
            t.reversed_cars = vec![1];
            t.tag_wheel_loads_rel_std = Some(0.0);
            t.loads = (0..12u32)
                .flat_map(|a| {
                    [Side::Left, Side::Right].map(|side| flatd_twin::scenario::WheelLoad {
                        axle: a,
                        side,
                        static_load_n: 60e3
                            + 200.0 * a as f64
                            + if side == Side::Right { 50.0 } else { 0.0 },
                    })
                })
                .collect();
        });
        let tr = &rec.truth[0];
        let truth = |a: u32, side: Side| {
            tr.wheels
                .iter()
                .find(|w| w.axle_index == a && w.side == side)
                .expect("truth wheel")
                .static_load_n
        };
        let (corr, model, mut prov) = load_artifacts(&site, None, None).expect("artifacts");
        let ext = load_external_load_model(&site, None, &mut prov).expect("external load model");
        assert!(
            ext.is_some(),
            "shipped load-ratio-gp-ext.json for the example site: {prov:?}"
        );
        let mut p = Pipeline::new(&site, corr, model).expect("pipeline");
        p.set_external_load_model(ext);
        let got = feed(&mut p, &rec, true);
        assert_eq!(got.len(), 24, "every wheel");
        let mut estimated = 0;
        for (o, _) in &got {
            let r = &o.record;
            let want = truth(r.axle_index, r.side);
            let ext = r.static_load_ext_n.unwrap_or_else(|| {
                panic!(
                    "axle {} {:?}: no external load; flags {:?}; id {:?}; tags {:?}",
                    r.axle_index, r.side, r.flags, r.vehicle_id, rec.vehicle_tags
                )
            });
            assert!(
                (ext - want).abs() < 1e-6,
                "axle {} {:?}: {ext} against {want}",
                r.axle_index,
                r.side
            );
            if let Some(e) = &r.estimate {
                assert_eq!(e.static_load_n, ext, "axle {} {:?}", r.axle_index, r.side);
                estimated += 1;
            }
        }
        // The flat (axle 4 left) struck on the site: it gets the external-load model's estimate.
        let flat = &got
            .iter()
            .find(|(o, _)| o.record.axle_index == 4 && o.record.side == Side::Left)
            .expect("flat wheel")
            .0
            .record;
        assert!(flat.impact_detected && flat.estimate.is_some(), "{flat:?}");
        assert!(estimated >= 1);

        // Every record says the train ran against x, as the sensors measured it. With tags
        // that give no direction, or one that contradicts the sensors (a reader set up the
        // wrong way round), the loads still reach their own wheels: the sides are the
        // sensors'. The contradiction is said on every record.
        assert!(got.iter().all(|(o, _)| o.record.direction == Some(-1)));
        for said in [None, Some(1)] {
            let mut retagged = rec.clone();
            for tag in &mut retagged.vehicle_tags {
                tag.direction = said;
            }
            let mut p = Pipeline::new(&site, None, None).expect("pipeline");
            let got = feed(&mut p, &retagged, true);
            assert_eq!(got.len(), 24, "every wheel");
            for (o, _) in &got {
                let r = &o.record;
                let want = truth(r.axle_index, r.side);
                assert!(
                    r.static_load_ext_n.is_some_and(|l| (l - want).abs() < 1e-6),
                    "tags with direction {said:?}: axle {} {:?}: {:?} against {want}",
                    r.axle_index,
                    r.side,
                    r.static_load_ext_n
                );
                let flagged = r.flags.iter().any(|f| {
                    f.detail
                        .contains("says direction 1, the sensors measured -1")
                });
                assert_eq!(flagged, said.is_some(), "{said:?}: {:?}", r.flags);
            }
        }

        // Loads for 3 axles on a 4-axle car: not used, said on each of its records.
        let mut short = rec.clone();
        for tag in &mut short.vehicle_tags {
            if let Some(l) = &mut tag.wheel_loads_n {
                l.truncate(3);
            }
        }
        let mut p = Pipeline::new(&site, None, None).expect("pipeline");
        for (o, _) in feed(&mut p, &short, true) {
            let r = &o.record;
            assert_eq!(r.static_load_ext_n, None);
            assert!(
                r.flags.iter().any(|f| f.code == FlagCode::Other
                    && f.detail
                        .contains("wheel loads for 3 axles, the DSP found 4")),
                "{:?}",
                r.flags
            );
        }
    }

    /// The weigh-in-motion scenario (`config/scenarios/wim-loads.toml`: four flats at 50
    /// km/h, tags with loads 3 % off): every flat wheel strikes on the site and is estimated
    /// by the external-load model on its tag's load, none of them flagged `impact_not_own`;
    /// the healthy wheel 2.2 m behind the 80 mm flat on its rail (axle 10 left) picks up that
    /// flat's ring-down as a strike whose deconvolved force does not unload before it
    /// (session 32: reported as its impact, estimated 1.68-1.70 for a truth of 1.07, and
    /// marked). Since session 33 that strike is withheld: no impact, no estimate, the flag
    /// saying what was seen, and the wheel's features those of a wheel without an impact.
    #[test]
    fn wim_scenario_estimates_flats_on_their_tag_loads_and_withholds_a_neighbours_strike() {
        let (site, rec) = simulated("config/scenarios/wim-loads.toml", |_| {});
        let tr = &rec.truth[0];
        let (corr, model, mut prov) = load_artifacts(&site, None, None).expect("artifacts");
        let ext = load_external_load_model(&site, None, &mut prov).expect("external load model");
        let mut p = Pipeline::new(&site, corr, model).expect("pipeline");
        p.set_external_load_model(ext);
        let got = feed(&mut p, &rec, true);
        assert_eq!(got.len(), 32, "every wheel");
        let not_own = |r: &WheelRecord| r.flags.iter().any(|f| f.code == FlagCode::ImpactNotOwn);
        for w in tr.wheels.iter().filter(|w| w.flat.is_some()) {
            let r = &got
                .iter()
                .find(|(o, _)| o.record.axle_index == w.axle_index && o.record.side == w.side)
                .expect("flat wheel")
                .0
                .record;
            let e = r.estimate.as_ref().unwrap_or_else(|| panic!("{r:?}"));
            assert_eq!(
                Some(e.static_load_n),
                r.static_load_ext_n,
                "axle {}",
                w.axle_index
            );
            assert!(
                !not_own(r),
                "axle {} {:?}: {:?}",
                w.axle_index,
                w.side,
                r.flags
            );
        }
        let neighbour = &got
            .iter()
            .find(|(o, _)| o.record.axle_index == 10 && o.record.side == Side::Left)
            .expect("axle 10 left")
            .0
            .record;
        assert!(
            !neighbour.impact_detected
                && neighbour.impact_time_ns.is_none()
                && neighbour.strike_force_n.is_none()
                && neighbour.estimate.is_none()
                && not_own(neighbour),
            "{neighbour:?}"
        );
        let why = &neighbour
            .flags
            .iter()
            .find(|f| f.code == FlagCode::ImpactNotOwn)
            .unwrap()
            .detail;
        assert!(
            why.contains("below 0.25") && why.contains("no impact is reported"),
            "{why}"
        );
        // Its features are a healthy wheel's: below every flat wheel's on the train.
        let peak = |r: &WheelRecord| r.features.as_ref().map_or(f64::NAN, |f| f.peak_mps2);
        let flat_min = got
            .iter()
            .filter(|(o, _)| o.record.impact_detected)
            .map(|(o, _)| peak(&o.record))
            .fold(f64::INFINITY, f64::min);
        assert!(
            peak(neighbour) < flat_min,
            "{} against {flat_min}",
            peak(neighbour)
        );
        impacts_only_on_the_flats(&got, tr);
    }

    /// Every flat wheel of the train reports an impact, and no healthy one does (issue 5: at
    /// least 99 % of the flats, impacts on at most 0.5 % of the healthy wheels).
    fn impacts_only_on_the_flats(got: &[(WheelOutput, i64)], tr: &flatd_types::PassageTruth) {
        let flats: Vec<(u32, Side)> = tr
            .wheels
            .iter()
            .filter(|w| w.flat.is_some())
            .map(|w| (w.axle_index, w.side))
            .collect();
        for (o, _) in got {
            let r = &o.record;
            assert_eq!(
                r.impact_detected,
                flats.contains(&(r.axle_index, r.side)),
                "axle {} {:?}: {:?}",
                r.axle_index,
                r.side,
                r.flags
            );
        }
    }

    /// A neighbour's strike read far from where it struck (`tests/scenarios/neighbour-strike.toml`:
    /// four cars at 60 km/h against x, four flats of 60-100 mm): the 80 mm flat of axle 7 left
    /// strikes again two turns on, and the burst lands on the healthy wheel of axle 6 on the
    /// same rail, 4.4 m from the sensors, where the deconvolved force unloads by 6 times the
    /// wheel's weighed load before the strike. Withheld since session 33 (session 32 reported
    /// it as that wheel's impact, out of the corrected range).
    #[test]
    fn a_strike_that_unloads_a_wheel_by_more_than_its_load_is_withheld() {
        let (site, rec) = simulated("tests/scenarios/neighbour-strike.toml", |_| {});
        let tr = &rec.truth[0];
        let (corr, model, _) = load_artifacts(&site, None, None).expect("artifacts");
        let mut p = Pipeline::new(&site, corr, model).expect("pipeline");
        let got = feed(&mut p, &rec, true);
        assert_eq!(got.len(), 2 * tr.axle_offsets_m.len(), "every wheel");
        impacts_only_on_the_flats(&got, tr);
        let r = &got
            .iter()
            .find(|(o, _)| o.record.axle_index == 6 && o.record.side == Side::Left)
            .expect("axle 6 left")
            .0
            .record;
        let why = &r
            .flags
            .iter()
            .find(|f| f.code == FlagCode::ImpactNotOwn)
            .unwrap_or_else(|| panic!("{r:?}"))
            .detail;
        assert!(
            why.contains("times the wheel's weighed") && why.contains("above 2"),
            "{why}"
        );
        // The flats keep their estimates, unflagged.
        for (o, _) in got.iter().filter(|(o, _)| o.record.impact_detected) {
            assert!(o.record.estimate.is_some(), "{:?}", o.record);
            assert!(
                o.record
                    .flags
                    .iter()
                    .all(|f| f.code != FlagCode::ImpactNotOwn),
                "{:?}",
                o.record.flags
            );
        }
    }

    /// Bogie release with a tag reader (issue 7): three metro cars at 20 km/h
    /// (`tests/scenarios/slow-train.toml`, tags as a reader at the site origin gives them).
    /// Each wheel goes out with its vehicle's id once that vehicle's tag is in, while the rest
    /// of the train still passes; the whole-train rule then agrees (one note, matched).
    #[test]
    fn tagged_slow_train_is_identified_vehicle_by_vehicle_while_it_passes() {
        let (site, rec) = simulated("tests/scenarios/slow-train.toml", |_| {});
        let tr = &rec.truth[0];
        let mut p = Pipeline::new(&site, None, None).expect("pipeline");
        let got = feed(&mut p, &rec, false);
        assert_eq!(got.len(), 2 * tr.axle_offsets_m.len(), "every wheel");
        let t_last = tr.t_axle0_at_origin_ns
            + (tr.axle_offsets_m.last().unwrap() / tr.speed_mps * 1e9) as i64;
        let mut ids = rec.vehicle_tags.clone();
        ids.sort_by_key(|t| t.time_ns);
        for (o, t) in &got {
            let r = &o.record;
            let car = (r.axle_index / 4) as usize;
            assert_eq!(
                r.vehicle_id.as_deref(),
                Some(ids[car].vehicle_id.as_str()),
                "axle {} {:?}",
                r.axle_index,
                r.side
            );
            let key = o.key.as_ref().expect("key");
            assert_eq!(key.axle_index, r.axle_index % 4);
            assert_eq!(key.side, r.side);
            if car == 0 {
                assert!(
                    *t < t_last,
                    "axle {} held until the train ended",
                    r.axle_index
                );
            }
        }
        let notes = p.take_identity_notes();
        assert_eq!(
            notes,
            vec![IdentityNote {
                train_index: 0,
                outcome: Identified::Matched { vehicles: 3 }
            }]
        );
        assert!(got.iter().any(|(o, _)| o.record.side == Side::Left));
    }
}
