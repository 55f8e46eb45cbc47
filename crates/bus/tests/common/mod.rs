//! Shared helpers of the bus integration tests: unique service prefixes and sample data.
#![allow(dead_code)]

use std::sync::atomic::{AtomicU32, Ordering};

use flatd_types::{
    Alert, DetectorHealth, FeatureSet, FlagCode, QualityFlag, SensorState, Side, WheelAddress,
    WheelEstimate, WheelRecord,
};

/// A service prefix no other test (or test process) uses.
pub fn unique_prefix(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "flatd-test/{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A temporary directory no other test uses.
pub fn unique_dir(tag: &str) -> std::path::PathBuf {
    static N: AtomicU32 = AtomicU32::new(0);
    let d = std::env::temp_dir().join(format!(
        "flatd-bus-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Wheel record number `i` of a deterministic series (flag details empty: the payload carries
/// codes and channels only).
pub fn record(i: u32) -> WheelRecord {
    let t = 1_765_000_000_000_000_000 + i as i64 * 37_000_000;
    WheelRecord {
        train_index: i / 16,
        axle_index: (i % 16) / 2,
        side: if i % 2 == 0 { Side::Left } else { Side::Right },
        bogie_index: Some((i % 16) / 4),
        vehicle_index: if i % 3 == 0 { None } else { Some((i % 16) / 8) },
        vehicle_id: if i % 4 == 0 {
            Some(format!("31 80 665 {i:04}-5"))
        } else {
            None
        },
        speed_mps: 10.0 + i as f64 * 0.25,
        passage_time_ns: t,
        direction: None,
        impact_detected: i % 5 == 0,
        impact_time_ns: (i % 5 == 0).then_some(t + 1234),
        impact_position_m: (i % 5 == 0).then_some(0.125 * i as f64),
        features: Some(FeatureSet::from_array([1.0 + i as f64, 2.0, 3.0, 4.5])),
        sensor_features: Vec::new(),
        corrected_features: (i % 2 == 0)
            .then(|| FeatureSet::from_array([0.5, 0.25, 0.125, i as f64])),
        severity: Some(0.1 * i as f64),
        static_load_est_n: None,
        static_load_ext_n: None,
        strike_force_n: None,
        strike_unloading_n: None,
        estimate: (i % 7 != 0).then_some(WheelEstimate {
            load_ratio: 1.0 + 0.01 * i as f64,
            load_ratio_std: 0.05,
            peak_force_n: 80e3 + 1e3 * i as f64,
            peak_force_std_n: 4e3,
            static_load_n: 80e3,
            out_of_domain: i % 11 == 0,
            clipped: i % 5 == 0,
            load_ratio_interval_95: (i % 3 != 0).then_some([0.9 + 0.01 * i as f64, 1.2]),
            peak_force_interval_95_n: (i % 3 != 0).then_some([72e3, 96e3 + 1e3 * i as f64]),
        }),
        flags: if i % 6 == 0 {
            vec![QualityFlag {
                code: FlagCode::Gap,
                channel: Some(2),
                detail: String::new(),
            }]
        } else {
            vec![]
        },
    }
}

/// Alert number `i` of a deterministic series with sequence number `i + 1`.
pub fn alert(site: &str, i: u32) -> Alert {
    let r = record(i);
    Alert {
        id: flatd_bus::alert_id(site, r.passage_time_ns, r.axle_index, r.side),
        seq: i as u64 + 1,
        level: 1 + (i % 3) as u8,
        level_name: ["advisory", "alarm", "critical"][(i % 3) as usize].to_string(),
        wheel: WheelAddress {
            train_index: r.train_index,
            axle_index: r.axle_index,
            side: r.side,
            vehicle_index: r.vehicle_index,
            vehicle_id: r.vehicle_id.clone(),
        },
        passage_time_ns: r.passage_time_ns,
        speed_mps: r.speed_mps,
        peak_force_n: 210e3 + 1e3 * i as f64,
        peak_force_std_n: 9e3,
        load_ratio: 2.8,
        load_ratio_std: 0.12,
        // Every other alert carries its intervals (as an alert from a model with quantiles).
        load_ratio_interval_95: (i % 2 == 0).then_some([2.58, 3.07]),
        peak_force_interval_95_n: (i % 2 == 0).then_some([
            0.92 * (210e3 + 1e3 * i as f64),
            1.1 * (210e3 + 1e3 * i as f64),
        ]),
        decided_on: flatd_types::AlertBasis::from_code((i % 3) as u8).unwrap(),
        clipped: i % 5 == 0,
        severity: 4.0 + i as f64,
    }
}

/// Health report number `i`.
pub fn health(i: u32) -> DetectorHealth {
    let mut sensors = [SensorState::Ok; 6];
    sensors[(i % 6) as usize] = SensorState::Noisy;
    DetectorHealth {
        t_ns: 1_765_000_000_000_000_000 + i as i64,
        sensors,
        fit_to_judge: i % 2 == 0,
        detail: format!("report {i}: channel {} noisy", i % 6),
    }
}
