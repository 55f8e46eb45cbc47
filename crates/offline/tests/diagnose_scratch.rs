//! scratch timing (to be removed)
use flatd_twin::{TwinModel, TwinOptions};
use flatd_types::{Side, Site};
#[test]
fn timing() {
    let site = Site::from_file(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/site-example.toml")).unwrap();
    for opts in [TwinOptions::default(), TwinOptions { dt_s: 1.0/(2.0*25600.0), bays_before_after: 2, margin_bays: 4, ..Default::default() }] {
        let t = std::time::Instant::now();
        let m = TwinModel::new(&site, &opts).unwrap();
        let t1 = t.elapsed();
        let r = m.run_wheel(&m.default_run(Side::Left, 20.0)).unwrap();
        eprintln!("new {:?} run {:?} ndof {} n {}", t1, t.elapsed() - t1, m.n_dof(), r.accel_mps2[0].len());
    }
}
