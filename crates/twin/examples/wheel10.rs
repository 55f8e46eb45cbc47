//! The bench case outside criterion, for `/usr/bin/time -v`: one wheel over 10 bays at 24 m/s
//! (rounded 60 x 0.35 mm flat) at the validated time step, repeated `N` times (argument).
use flatd_twin::sim::SensorSpec;
use flatd_twin::{TrackLayout, TwinModel, TwinOptions};
use flatd_types::{FlatShape, FlatSpec, Side, Site};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let site = Site::from_file("config/site-example.toml")?;
    let mut layout = TrackLayout::from_site(&site);
    layout.zone_bays_m = vec![0.6, 0.6];
    layout.sensors = (0..3)
        .map(|i| SensorSpec {
            channel: i,
            side: Side::Left,
            position_m: 0.3 * (i + 1) as f64,
            range_mps2: 4903.0,
        })
        .collect();
    let model = TwinModel::from_layout(&layout, &TwinOptions::default())?;
    let mut run = model.default_run(Side::Left, 24.0);
    run.flat = Some(FlatSpec {
        shape: FlatShape::Rounded,
        length_m: 0.06,
        depth_m: Some(0.35e-3),
        angle_rad: 0.6 / 0.46,
    });
    let (a, b) = model.run_extent_m();
    println!(
        "{} DOF, run {:.2} m ({:.1} bays), dt {:e} s",
        model.n_dof(),
        b - a,
        (b - a) / 0.6,
        model.dt_s()
    );
    let cpu0 = cpu_s();
    let t = Instant::now();
    for _ in 0..reps {
        let r = model.run_wheel(&run)?;
        std::hint::black_box(r);
    }
    println!(
        "wall {:.3} s/run, process CPU {:.3} s/run",
        t.elapsed().as_secs_f64() / reps as f64,
        (cpu_s() - cpu0) / reps as f64
    );
    Ok(())
}

/// User + system CPU time of this process, s (from /proc/self/stat).
fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let f: Vec<&str> = s
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}
