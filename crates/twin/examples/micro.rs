//! Micro-timing of the band kernels on the example site's effective matrix, against faer's
//! sparse Cholesky for the same solve.
use faer::prelude::*;
use faer::sparse::{SparseColMat, Triplet};
use flatd_twin::*;
use flatd_types::Site;
use std::time::Instant;
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let site = Site::from_file("config/site-example.toml")?;
    let model = TwinModel::new(&site, &TwinOptions::default())?;
    let fe = model.track_fe();
    let n = fe.n_dof;
    let dt = model.dt_s();
    let mut keff = fe.k.clone();
    keff.axpy(4.0 / (dt * dt), &fe.m);
    keff.axpy(2.0 / dt, &fe.c);
    let reps = 20000;
    let ldl = band::BandLdl::new(&keff).unwrap();
    let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
    let mut x = b.clone();
    let t = Instant::now();
    for _ in 0..reps {
        x.copy_from_slice(&b);
        ldl.solve_in_place(&mut x);
    }
    println!(
        "band LDL^T solve: {:?}/call (n = {n}, half bandwidth {})",
        t.elapsed() / reps,
        keff.bw()
    );
    let mut trip = Vec::new();
    for i in 0..n {
        for j in i.saturating_sub(keff.bw())..=i {
            let v = keff.get(i, j);
            if v != 0.0 {
                trip.push(Triplet::new(i, j, v));
            }
        }
    }
    let a = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &trip)
        .map_err(|e| format!("{e:?}"))?;
    let llt = a
        .sp_cholesky(faer::Side::Lower)
        .map_err(|e| format!("{e:?}"))?;
    let mut y = b.clone();
    let t = Instant::now();
    for _ in 0..reps {
        y.copy_from_slice(&b);
        llt.solve_in_place(faer::MatMut::from_column_major_slice_mut(&mut y, n, 1));
    }
    println!("faer sparse Cholesky solve: {:?}/call", t.elapsed() / reps);
    let diff = x
        .iter()
        .zip(&y)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max);
    let scale = x.iter().fold(0.0f64, |m, p| m.max(p.abs()));
    println!("max difference {:.2e} (relative to {:.2e})", diff, scale);
    let mut z = vec![0.0; n];
    let t = Instant::now();
    for _ in 0..reps {
        fe.m.matvec(&x, &mut z);
    }
    println!("band matvec: {:?}/call", t.elapsed() / reps);
    Ok(())
}
