//! Micro-timing of the band kernels on the example site's track.
use flatd_twin::*;
use flatd_types::Site;
use std::time::Instant;
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let site = Site::from_file("config/site-example.toml")?;
    let model = TwinModel::new(&site, &TwinOptions::default())?;
    let fe = model.track_fe();
    let n = fe.n_dof;
    let ldl = band::BandLdl::new(&fe.k).unwrap();
    let mut x = vec![1.0; n];
    let mut y = vec![0.0; n];
    let t = Instant::now();
    for _ in 0..10000 { ldl.solve_in_place(&mut x); x[0] += 1.0; }
    println!("solve {:?}/call", t.elapsed() / 10000);
    let t = Instant::now();
    for _ in 0..10000 { fe.m.matvec(&x, &mut y); x[1] += y[2] * 1e-30; }
    println!("matvec {:?}/call", t.elapsed() / 10000);
    Ok(())
}
