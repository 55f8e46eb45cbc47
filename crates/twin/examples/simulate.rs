//! Runs a scenario and prints a summary of the recording and its truth:
//! `cargo run --release -p flatd-twin --example simulate -- config/scenarios/healthy-metro.toml`.
use flatd_twin::{simulate, Scenario};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .ok_or("usage: simulate SCENARIO.toml")?;
    let sc = Scenario::from_file(&path)?;
    let site = sc.load_site()?;
    let t = std::time::Instant::now();
    let rec = simulate(&site, &sc, &|f| eprint!("\r{:5.1} %", 100.0 * f))?;
    eprintln!();
    println!(
        "{path}: {} samples x 6 at {} Hz from t0 {} ns, {:?}",
        rec.channels[0].len(),
        rec.fs_hz,
        rec.t0_ns,
        t.elapsed()
    );
    for (c, ch) in rec.channels.iter().enumerate() {
        let pk = ch.iter().fold(0f32, |m, x| m.max(x.abs()));
        let rms = (ch.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / ch.len() as f64).sqrt();
        println!("  ch{c}: peak {pk:.1} m/s2, rms {rms:.2} m/s2");
    }
    for p in &rec.truth {
        println!(
            "train {} v {:.2} m/s, {} axles",
            p.train_index,
            p.speed_mps,
            p.axle_offsets_m.len()
        );
        for w in &p.wheels {
            if w.flat.is_some() || w.load_ratio > 1.2 {
                println!(
                    "  axle {} {:?}: ratio {:.3} peak {:.1} kN impacts {:?}",
                    w.axle_index,
                    w.side,
                    w.load_ratio,
                    w.peak_contact_force_n / 1e3,
                    w.impacts
                        .iter()
                        .map(|i| (i.position_m * 1000.0).round() / 1000.0)
                        .collect::<Vec<_>>()
                );
            }
        }
        let max_h = p
            .wheels
            .iter()
            .filter(|w| w.flat.is_none())
            .map(|w| w.load_ratio)
            .fold(0.0, f64::max);
        println!("  healthy max ratio {max_h:.3}");
    }
    Ok(())
}
