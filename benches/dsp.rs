//! Criterion benches of the DSP: streaming ingest (ring, decimation, envelope, activity), the
//! batch analysis of one passage (axles, impacts, features), band-pass zero-phase filtering of
//! one impact window, and the whole analysis of a recorded passage, pushed as acquisition would.
//! Input: a synthetic two-car passage at 20 m/s with two flats (flatd_dsp::synth), six channels
//! at 25.6 kHz. Throughput is reported in samples per channel: divide by 25 600 for seconds.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use flatd_dsp::filter::{Band, Sos};
use flatd_dsp::synth::{generate, SynthNoise, SynthTrain};
use flatd_dsp::Analyzer;
use flatd_types::Site;

fn site() -> Site {
    Site::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/site-example.toml"
    ))
    .expect("example site")
}

fn bench(c: &mut Criterion) {
    let site = site();
    let tr = SynthTrain::two_car(20.0, 2.0, flatd_dsp::synth::two_flats());
    // 2 s lead-in, 2.4 s of train, then quiet: the analysis window ends 0.6 s after the last
    // activity and the passage closes 0.9 s after it (1.5x its 12 m bogie gap at 20 m/s).
    let rec = generate(
        &site,
        std::slice::from_ref(&tr),
        SynthNoise::default(),
        9.0,
        1,
    );
    let blocks = rec.blocks(1024);
    let n = rec.channels[0].len() as u64;
    let mut g = c.benchmark_group("dsp");
    g.sample_size(10);
    g.measurement_time(std::time::Duration::from_secs(4));
    g.throughput(Throughput::Elements(n));
    g.bench_function("whole_recording_push_finish", |b| {
        b.iter_batched(
            || Analyzer::new(&site, None).expect("plan"),
            |mut an| {
                let mut k = 0;
                for bl in &blocks {
                    k += an.push(bl).len();
                }
                k += an.finish().len();
                assert_eq!(k, 16);
                an
            },
            BatchSize::LargeInput,
        )
    });
    // The same with the strike-force deconvolution, as the product runs (the transfer planned
    // once, outside the timing).
    let so = flatd_dsp::StrikeOptions::default();
    let transfer: std::sync::Arc<dyn flatd_dsp::StrikeTransfer> = std::sync::Arc::new(
        flatd_offline::strike::TwinStrikeTransfer::new(&site, &so).expect("transfer"),
    );
    g.bench_function("whole_recording_push_finish_with_strike", |b| {
        b.iter_batched(
            || {
                let mut an = Analyzer::new(&site, None).expect("plan");
                an.set_strike_transfer(transfer.clone(), so)
                    .expect("strike");
                an
            },
            |mut an| {
                let mut k = 0;
                let mut strikes = 0;
                for bl in &blocks {
                    let r = an.push(bl);
                    strikes += r.iter().filter(|w| w.strike_force_n.is_some()).count();
                    k += r.len();
                }
                let r = an.finish();
                strikes += r.iter().filter(|w| w.strike_force_n.is_some()).count();
                k += r.len();
                assert_eq!(k, 16);
                assert!(strikes >= 2, "{strikes} strikes deconvolved");
                an
            },
            BatchSize::LargeInput,
        )
    });
    // The same with one faulty sensor (`flatd_dsp::faults`):
    // - stuck beyond its range for 3 s over the passage (a failed sensor): until session 34 the
    //   weighing gave every 10 ms of it two columns of its own, and this ran 14 times the clean
    //   analysis' time;
    // - its polarity reversed (mounted upside down or wired backwards): since session 35 the
    //   channel check finds it and the window is analysed again without it (until then this
    //   lost the flat axle 2, and `k == 16` failed).
    for (name, fault) in [
        (
            "whole_recording_push_finish_with_strike_stuck_sensor",
            flatd_dsp::faults::Fault::Stuck {
                channel: 4,
                at: 0.2,
                len: 3.0 / 9.0,
                value: 5000.0,
            },
        ),
        (
            "whole_recording_push_finish_with_strike_reversed_sensor",
            flatd_dsp::faults::Fault::Gain {
                channel: 4,
                gain: -1.0,
            },
        ),
    ] {
        let faulty =
            flatd_dsp::faults::faulty_blocks(rec.t0_ns, rec.fs_hz, &rec.channels, 1024, &[fault]);
        g.bench_function(name, |b| {
            b.iter_batched(
                || {
                    let mut an = Analyzer::new(&site, None).expect("plan");
                    an.set_strike_transfer(transfer.clone(), so)
                        .expect("strike");
                    an
                },
                |mut an| {
                    let mut k = 0;
                    for bl in &faulty {
                        k += an.push(bl).len();
                    }
                    k += an.finish().len();
                    assert_eq!(k, 16);
                    an
                },
                BatchSize::LargeInput,
            )
        });
    }
    // Ingest alone: the same samples with the analysis of the passage taken out (quiet copy).
    let quiet = generate(&site, &[], SynthNoise::default(), 9.0, 2);
    let qblocks = quiet.blocks(1024);
    g.bench_function("stage_ingest_ring_decimate_activity", |b| {
        b.iter_batched(
            || Analyzer::new(&site, None).expect("plan"),
            |mut an| {
                for bl in &qblocks {
                    an.push(bl);
                }
                an
            },
            BatchSize::LargeInput,
        )
    });
    let mut an = Analyzer::new(&site, None).expect("plan");
    for bl in &blocks {
        an.push(bl);
    }
    an.finish();
    g.bench_function("stage_passage_analysis", |b| {
        b.iter(|| an.reanalyse_last().map(|p| p.records.len()))
    });
    g.finish();

    let mut g = c.benchmark_group("dsp_filters");
    g.sample_size(10);
    let bp = Sos::butterworth(2, Band::BandPass(900.0, 1200.0), 25600.0).expect("design");
    let x: Vec<f64> = rec.channels[0][51200..51200 + 3328]
        .iter()
        .map(|v| f64::from(*v))
        .collect();
    let mut y = vec![0.0; x.len()];
    let mut s = Vec::new();
    g.throughput(Throughput::Elements(x.len() as u64));
    g.bench_function("bandpass_filtfilt_impact_window_130ms", |b| {
        b.iter(|| bp.filtfilt(&x, &mut y, &mut s))
    });
    g.bench_function("design_butterworth_bandpass", |b| {
        b.iter(|| Sos::butterworth(2, Band::BandPass(900.0, 1200.0), 25600.0))
    });
    g.finish();

    // The strike-force deconvolution of one impact (three sensors, the twin's FE transfer of
    // the site), and its planning (the FE track factorised at every band frequency).
    let mut g = c.benchmark_group("dsp_strike");
    g.sample_size(10);
    let so = flatd_dsp::StrikeOptions::default();
    g.bench_function("plan_twin_transfer", |b| {
        b.iter(|| flatd_offline::strike::TwinStrikeTransfer::new(&site, &so).expect("transfer"))
    });
    let tr = std::sync::Arc::new(
        flatd_offline::strike::TwinStrikeTransfer::new(&site, &so).expect("transfer"),
    );
    let est = flatd_dsp::StrikeEstimator::new(tr, so, site.fs_hz).expect("plan");
    let n = est.window_samples();
    let i0 = 51200usize;
    let wins: Vec<Vec<f64>> = (0..3)
        .map(|c| {
            rec.channels[c][i0..i0 + n]
                .iter()
                .map(|v| f64::from(*v))
                .collect()
        })
        .collect();
    let w: Vec<flatd_dsp::SensorWindow> = [2.1, 2.7, 3.3]
        .iter()
        .zip(&wins)
        .map(|(x, a)| flatd_dsp::SensorWindow {
            x_m: *x,
            accel_mps2: a,
        })
        .collect();
    g.bench_function("strike_force_one_impact_3_sensors", |b| {
        b.iter(|| est.estimate(2.45, &w).expect("estimate"))
    });
    // The strike's position from the sensors' agreement (33 load points over +-8 cm).
    g.bench_function("locate_one_impact_3_sensors", |b| {
        b.iter(|| est.locate(2.45, &w).expect("locate"))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
