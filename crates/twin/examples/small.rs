//! Probe: healthy and small-flat wheels at 60 km/h on the example site, rail peaks and ratios.
use flatd_twin::*;
use flatd_types::{FlatShape, FlatSpec, Side, Site};
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let site = Site::from_file("config/site-example.toml")?;
    let model = TwinModel::new(&site, &TwinOptions::default())?;
    let pk = |r: &WheelResult| {
        r.accel_mps2
            .iter()
            .map(|c| c.iter().fold(0f32, |m, x| m.max(x.abs())))
            .fold(0f32, f32::max)
    };
    let v = 60.0 / 3.6;
    let mut run = model.default_run(Side::Left, v);
    let r = model.run_wheel(&run)?;
    println!("smooth: ratio {:.3} accel peak {:.1}", r.load_ratio, pk(&r));
    run.roughness = Some(RoughnessSpec {
        seed: 5,
        ..Default::default()
    });
    let r = model.run_wheel(&run)?;
    println!("rough: ratio {:.3} accel peak {:.1}", r.load_ratio, pk(&r));
    for (l, d) in [
        (0.02, 0.02e-3),
        (0.02, 0.05e-3),
        (0.03, 0.05e-3),
        (0.03, 0.15e-3),
    ] {
        run.roughness = None;
        run.flat = Some(FlatSpec {
            shape: FlatShape::Rounded,
            length_m: l,
            depth_m: Some(d),
            angle_rad: 2.7 / 0.46,
        });
        let r = model.run_wheel(&run)?;
        println!(
            "flat {l} {d}: ratio {:.3} accel peak {:.1}",
            r.load_ratio,
            pk(&r)
        );
    }
    Ok(())
}
