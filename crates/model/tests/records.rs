//! Data-set file round trip and the per-wheel estimate from a `WheelRecord`.

use flatd_model::*;
use flatd_types::{
    FeatureSet, FlagCode, FlatShape, FlatSpec, QualityFlag, Side, WheelEstimate, WheelRecord,
};

fn row(i: u64) -> DatasetRow {
    let s = 1.0 + 0.01 * i as f64;
    let f = FeatureSet {
        peak_mps2: 60.0 * s,
        rms_mps2: 12.0 * s,
        rms_pp1_mps2: 4.0 * s.sqrt(),
        rms_pp2_mps2: 2.0 / s,
    };
    DatasetRow {
        index: i,
        flat: (i % 3 != 0).then_some(FlatSpec {
            shape: if i % 2 == 0 {
                FlatShape::New
            } else {
                FlatShape::Intermediate { wear: 0.3 }
            },
            length_m: 0.01 + 0.001 * i as f64,
            depth_m: None,
            angle_rad: 0.1 * i as f64,
        }),
        flat_depth_m: 1e-4,
        speed_mps: 5.6 + 0.37 * i as f64,
        speed_est_mps: None,
        static_load_n: 60e3 + 500.0 * i as f64,
        static_load_est_n: None,
        static_load_ext_n: None,
        strike_force_n: Some(40e3 * s),
        strike_unloading_n: None,
        impact_detected: i % 3 != 0,
        impact_position_m: (i % 3 != 0).then_some(0.3),
        impact_position_true_m: None,
        features_clipped: false,
        features: f,
        corrected_features: f,
        severity: 0.5 * f.peak_mps2,
        load_ratio: 1.0 + 0.02 * i as f64 + 0.01 * ((i as f64) * 0.7).sin(),
        peak_contact_force_n: 1.0,
    }
}

fn dataset(n: u64) -> Dataset {
    Dataset {
        header: DatasetHeader {
            flatd_dataset: DATASET_SCHEMA_VERSION,
            twin_version: "twin-1".into(),
            site_id: "example".into(),
            site_hash: "h".into(),
            corrections_hash: None,
            seed: 3,
            n_requested: n as usize,
            command_line: "test".into(),
            n_skipped: 0,
            n_skipped_by_reason: Default::default(),
        },
        rows: (0..n).map(row).collect(),
    }
}

/// The wheel record operation would give the row's wheel: an impact at 0.3 m, the row's
/// features, speed and strike, no load reading, no flags.
fn record_of(r: &DatasetRow) -> WheelRecord {
    WheelRecord {
        train_index: 0,
        axle_index: 0,
        side: Side::Left,
        bogie_index: None,
        vehicle_index: None,
        vehicle_id: None,
        speed_mps: r.speed_mps,
        passage_time_ns: 0,
        direction: None,
        impact_detected: true,
        impact_time_ns: Some(0),
        impact_position_m: Some(0.3),
        features: Some(r.features),
        sensor_features: Vec::new(),
        corrected_features: Some(r.corrected_features),
        severity: Some(r.severity),
        static_load_est_n: None,
        static_load_ext_n: None,
        strike_force_n: r.strike_force_n,
        strike_unloading_n: None,
        estimate: None,
        flags: vec![],
    }
}

#[test]
fn dataset_round_trip_and_rejects_bad_version() {
    let ds = dataset(30);
    let dir = std::env::temp_dir().join(format!("flatd-ds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("d.jsonl");
    ds.save(&p).unwrap();
    assert_eq!(Dataset::load(&p).unwrap(), ds);
    let text = std::fs::read_to_string(&p).unwrap().replacen(
        "\"flatd_dataset\":1",
        "\"flatd_dataset\":7",
        1,
    );
    std::fs::write(&p, text).unwrap();
    let e = Dataset::load(&p).unwrap_err().to_string();
    assert!(e.contains("flatd_dataset") && e.contains('7'), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn estimate_uses_corrected_features_speed_and_load() {
    let ds = dataset(60);
    let opts = TrainOptions {
        restarts: 2,
        ..TrainOptions::default()
    };
    let (model, _) = train(&ds, &opts, "flatd train --test").unwrap();
    assert_eq!(model.file().provenance.dataset_seed, 3);
    assert_eq!(model.file().provenance.dataset_size, 60);
    assert_eq!(model.file().provenance.command_line, "flatd train --test");
    let r = &ds.rows[10];
    let mut rec = record_of(r);
    // A record without the strike force (not deconvolved) gets no estimate.
    let no_strike = WheelRecord {
        strike_force_n: None,
        ..rec.clone()
    };
    assert!(model.estimate(&no_strike, r.static_load_n).is_none());
    // The model's inputs include the static load: the row's own, so the two predictions match.
    let load = r.static_load_n;
    let e = model.estimate(&rec, load).expect("estimate");
    let p = model.predict_source(r).unwrap();
    assert_eq!(e.load_ratio, p.mean);
    assert_eq!(e.load_ratio_std, p.std);
    assert_eq!(e.peak_force_n, p.mean * load);
    assert_eq!(e.peak_force_std_n, p.std * load);
    assert_eq!(e.static_load_n, load);
    // The record carries the prediction's own 95 % interval, and the force's is the ratio's
    // times the load (this model has the library's identity output: mean ± 1.96 std; the log
    // output's quantiles are checked in tests/gp.rs).
    assert_eq!(e.load_ratio_interval_95, Some([p.lower_95, p.upper_95]));
    assert_eq!(
        e.peak_force_interval_95_n,
        Some([p.lower_95 * load, p.upper_95 * load])
    );
    assert!(
        p.lower_95 < e.load_ratio && e.load_ratio < p.upper_95,
        "{p:?}"
    );
    assert!(
        ((p.upper_95 - p.lower_95) - 2.0 * 1.96 * p.std).abs() <= 1e-12 * p.upper_95,
        "{p:?}"
    );
    // A training row is fitted to within its noise (labels carry 0.01 wiggle).
    assert!(
        (e.load_ratio - r.load_ratio).abs() < 0.02,
        "{} vs {}",
        e.load_ratio,
        r.load_ratio
    );
    assert!(!e.out_of_domain);
    // The product's estimate: a sensor left out (a flag with a channel) is the DSP's to
    // compensate and does not withhold it; a gap on every channel, a stop, an impact off the
    // correction grid, or no impact do. Every sensor of the rail clipped (saturated without a
    // channel) gives the estimate marked `clipped`, the figures otherwise the same.
    let flag = |code, channel| QualityFlag {
        code,
        channel,
        detail: String::new(),
    };
    let plain = model.estimate_wheel(&rec, load).expect("estimate");
    assert!(!plain.clipped);
    for (code, channel, given, bound) in [
        (FlagCode::Saturated, Some(2), true, false),
        (FlagCode::ChannelDead, Some(4), true, false),
        (FlagCode::Gap, Some(1), true, false),
        (FlagCode::Gap, None, false, false),
        (FlagCode::ChannelDead, None, false, false),
        (FlagCode::Saturated, None, true, true),
        (FlagCode::TrainStopped, None, false, false),
        (FlagCode::ImpactOutOfRange, None, false, false),
        (FlagCode::SpeedOutOfRange, None, true, false),
        (FlagCode::LoadOutOfRange, None, true, false),
    ] {
        let mut flagged = rec.clone();
        flagged.flags.push(flag(code, channel));
        let e = model.estimate_wheel(&flagged, load);
        assert_eq!(e.is_some(), given, "{code:?} on channel {channel:?}");
        if let Some(e) = e {
            assert_eq!(e.clipped, bound, "{code:?} on channel {channel:?}");
            assert_eq!(
                WheelEstimate {
                    clipped: false,
                    ..e
                },
                plain,
                "{code:?} on channel {channel:?}"
            );
        }
    }
    let mut no_impact = rec.clone();
    no_impact.impact_detected = false;
    assert!(model.estimate_wheel(&no_impact, load).is_none());
    // Bad load or missing corrected features: no estimate rather than a made-up one.
    assert!(model.estimate(&rec, 0.0).is_none());
    assert!(model.estimate(&rec, f64::NAN).is_none());
    rec.speed_mps = 200.0;
    assert!(model.estimate(&rec, load).unwrap().out_of_domain);
    rec.corrected_features = None;
    assert!(model.estimate(&rec, load).is_none());
    let rep = eval(&model, &ds).unwrap();
    assert_eq!(rep.n, 60);
    assert!(
        rep.rmse < 0.02 && rep.mae <= rep.rmse && rep.coverage_95 > 0.8,
        "{rep:?}"
    );
}

#[test]
fn log_training_names_the_dataset_row_below_the_offset() {
    let mut ds = dataset(30);
    ds.rows[12].load_ratio = 0.9;
    let opts = TrainOptions {
        restarts: 1,
        output_transform: OutputTransform::LogOffset { offset: 0.95 },
        ..TrainOptions::default()
    };
    // Trained on a filtered set, as the CLI does: the row is named by its own index.
    ds.rows.retain(|r| r.index != 3);
    let e = train(&ds, &opts, "test").unwrap_err().to_string();
    assert!(
        e.contains("index 12") && e.contains("row 11") && e.contains("0.9"),
        "{e}"
    );
}

/// A row whose rail clipped on every sensor, or that lacks an input, is never trained on,
/// whoever calls `train` (the CLI, or the diagnosis' re-training): the model is the one of
/// the other rows.
#[test]
fn training_leaves_out_rows_whose_rail_clipped() {
    let opts = TrainOptions {
        restarts: 1,
        ..TrainOptions::default()
    };
    let ds = dataset(30);
    let mut with_clipped = ds.clone();
    let mut extra = with_clipped.rows[5].clone();
    extra.index = 999;
    extra.features_clipped = true;
    extra.load_ratio = 9.0;
    with_clipped.rows.push(extra);
    // And a row lacking the strike force (no strike deconvolved): left out too.
    let mut lacking = with_clipped.rows[7].clone();
    lacking.index = 998;
    lacking.strike_force_n = None;
    lacking.load_ratio = 9.0;
    with_clipped.rows.push(lacking);
    let (a, _) = train(&ds, &opts, "test").unwrap();
    let (b, _) = train(&with_clipped, &opts, "test").unwrap();
    assert_eq!(b.file().provenance.dataset_size, 30);
    for r in &ds.rows {
        let (pa, pb) = (a.predict_source(r).unwrap(), b.predict_source(r).unwrap());
        assert_eq!((pa.mean, pa.std), (pb.mean, pb.std), "row {}", r.index);
    }
}

/// The external static load (a weigh-in-motion scale's): drawn per row about the true load
/// with the stated error, reproducibly and independently of another seed's draws; a model
/// on it records that error, refuses a mismatched option or file, and estimates a wheel from
/// the record's external load (its force based on it), none without one.
#[test]
fn external_load_draws_training_and_estimate() {
    let mut ds = dataset(2000);
    ds.draw_external_loads(0.02);
    let ln: Vec<f64> = ds
        .rows
        .iter()
        .map(|r| (r.static_load_ext_n.unwrap() / r.static_load_n).ln())
        .collect();
    let n = ln.len() as f64;
    let mean = ln.iter().sum::<f64>() / n;
    let sd = (ln.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    // Sampling sd of the sd: 0.02 / sqrt(2 n) = 0.0003; of the mean 0.00045.
    assert!((sd - 0.02).abs() < 0.0015, "sd {sd}");
    assert!(mean.abs() < 0.002, "mean {mean}");
    let mut again = dataset(2000);
    again.draw_external_loads(0.02);
    assert_eq!(again.rows, ds.rows, "reproducible from the seed");
    let mut other = dataset(2000);
    other.header.seed = 4;
    other.draw_external_loads(0.02);
    let same = other
        .rows
        .iter()
        .zip(&ds.rows)
        .filter(|(a, b)| a.static_load_ext_n == b.static_load_ext_n)
        .count();
    assert_eq!(same, 0, "another seed draws other loads");
    let mut exact = dataset(5);
    exact.draw_external_loads(0.0);
    assert!(exact
        .rows
        .iter()
        .all(|r| r.static_load_ext_n == Some(r.static_load_n)));

    let mut ds = dataset(60);
    let inputs = vec![
        InputName::LnPeakCorr,
        InputName::SpeedMps,
        InputName::ExternalLoadN,
    ];
    let opts = TrainOptions {
        restarts: 2,
        inputs: inputs.clone(),
        ..TrainOptions::default()
    };
    // No rows drawn, no error stated: refused, naming what is missing.
    let e = train(&ds, &opts, "t").unwrap_err().to_string();
    assert!(e.contains("external_load_rel_std"), "{e}");
    let with_sd = TrainOptions {
        external_load_rel_std: Some(0.01),
        ..opts.clone()
    };
    let e = train(&ds, &with_sd, "t").unwrap_err().to_string();
    assert!(e.contains("no row carries an external load"), "{e}");
    let e = train(
        &ds,
        &TrainOptions {
            external_load_rel_std: Some(0.01),
            restarts: 2,
            ..TrainOptions::default()
        },
        "t",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("not an input"), "{e}");
    ds.draw_external_loads(0.01);
    let (model, _) = train(&ds, &with_sd, "t").unwrap();
    assert!(model.takes_external_load());
    assert_eq!(model.file().external_load_rel_std, Some(0.01));
    // The file must state the error with the input, and not without it.
    let mut f = model.file().clone();
    f.external_load_rel_std = None;
    let e = GpModel::from_file(f, "m.json").unwrap_err().to_string();
    assert!(
        e.contains("m.json") && e.contains("external_load_rel_std"),
        "{e}"
    );
    let mut f = model.file().clone();
    f.external_load_rel_std = Some(1.5);
    assert!(GpModel::from_file(f, "m.json").is_err());

    let r = &ds.rows[10];
    let rec = WheelRecord {
        static_load_est_n: Some(0.8 * r.static_load_n),
        ..record_of(r)
    };
    assert!(
        model.estimate_wheel(&rec, 50e3).is_none(),
        "no external load"
    );
    let ext = r.static_load_ext_n.unwrap();
    let with = WheelRecord {
        static_load_ext_n: Some(ext),
        ..rec
    };
    let e = model.estimate_wheel(&with, 50e3).expect("estimate");
    let p = model.predict_source(r).unwrap();
    assert_eq!(e.load_ratio, p.mean);
    assert_eq!(e.static_load_n, ext);
    assert_eq!(e.peak_force_n, p.mean * ext);
}
