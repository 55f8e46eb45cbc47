//! Target tests on twin recordings (flatd-twin): axle count, speed and position on a healthy
//! train with roughness and noise, and flat impacts on the one-small-flat scenario.

use flatd_dsp::Analyzer;
use flatd_twin::{simulate, Scenario};
use flatd_types::WheelRecord;

fn scenario(name: &str) -> (Scenario, flatd_types::Site) {
    let p = format!("{}/../../config/scenarios/{name}", env!("CARGO_MANIFEST_DIR"));
    let sc = Scenario::from_file(&p).expect("scenario");
    let site = sc.load_site().expect("site");
    (sc, site)
}

fn analyse(site: &flatd_types::Site, rec: &flatd_twin::SimRecording) -> (Vec<WheelRecord>, Analyzer) {
    let mut an = Analyzer::new(site, None).expect("plan");
    let mut out = Vec::new();
    let n = rec.channels[0].len();
    let mut i = 0;
    while i < n {
        let j = (i + 1024).min(n);
        let mut b = flatd_types::SampleBlock::empty(rec.t0_ns + (i as f64 * 1e9 / rec.fs_hz).round() as i64, rec.fs_hz);
        for c in 0..6 {
            b.channels[c] = rec.channels[c][i..j].to_vec();
        }
        out.extend(an.push(&b));
        i = j;
    }
    out.extend(an.finish());
    (out, an)
}

#[test]
#[ignore = "diagnostic print"]
fn twin_debug() {
    let name = std::env::var("SC").unwrap_or("one-small-flat.toml".into());
    let (sc, site) = scenario(&name);
    let t = std::time::Instant::now();
    let rec = simulate(&site, &sc, &|_| {}).expect("simulate");
    println!("simulate {name}: {:.1} s for {:.1} s of signal", t.elapsed().as_secs_f64(), rec.channels[0].len() as f64 / rec.fs_hz);
    let (out, an) = analyse(&site, &rec);
    let pa = an.last_passage();
    if let Some(pa) = pa {
        println!("notes {:?}", pa.notes);
        for a in &pa.axles {
            println!("{a:?}");
        }
        for i in &pa.impacts {
            println!("{i:?}");
        }
    }
    for r in &out {
        println!("{}", serde_json::to_string(r).unwrap());
    }
    for tr in &rec.truth {
        println!("truth train {} dir {} v {} t0 {} offs {:?}", tr.train_index, tr.direction, tr.speed_mps, tr.t_axle0_at_origin_ns, tr.axle_offsets_m);
        for w in tr.wheels.iter().filter(|w| !w.impacts.is_empty()) {
            println!("  wheel {} {:?} ratio {:.3} impacts {:?}", w.axle_index, w.side, w.load_ratio, w.impacts);
        }
    }
}
