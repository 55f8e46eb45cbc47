//! Exploratory probe of the twin: timings and headline numbers on the example site.
use flatd_twin::*;
use flatd_types::{FlatShape, FlatSpec, Side, Site};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let site = Site::from_file("config/site-example.toml")?;
    let t = Instant::now();
    let model = TwinModel::new(&site, &TwinOptions::default())?;
    println!(
        "build {:?} n_dof {} bw {} dt {:e}",
        t.elapsed(),
        model.n_dof(),
        model.track_fe().k.bw(),
        model.dt_s()
    );
    let run = model.default_run(Side::Left, 24.0);
    let t = Instant::now();
    let r = model.run_wheel(&run)?;
    println!(
        "smooth run {:?} n_out {} mean {:.1} static {:.1} peak {:.1} lost {}",
        t.elapsed(),
        r.contact_force_n.len(),
        r.mean_contact_force_n,
        r.static_load_n,
        r.peak_contact_force_n,
        r.loss_of_contact
    );
    let amax = r
        .accel_mps2
        .iter()
        .map(|c| c.iter().fold(0f32, |m, x| m.max(x.abs())))
        .collect::<Vec<_>>();
    println!("accel max {amax:?}");
    for at in [SupportPoint::MidSpan, SupportPoint::OverSleeper] {
        let req = ImpactRequest::new(
            site.track.clone(),
            FlatSpec {
                shape: FlatShape::Rounded,
                length_m: 0.06,
                depth_m: Some(0.35e-3),
                angle_rad: 0.0,
            },
            24.0,
            at,
        );
        let t = Instant::now();
        let rep = impact(&req)?;
        println!(
            "{at:?}: {:?} peak {:.1} kN ratio {:.3} pos {:.3} target {:.3} lost {}",
            t.elapsed(),
            rep.peak_contact_force_n / 1e3,
            rep.load_ratio,
            rep.impact_position_m,
            rep.target_position_m,
            rep.loss_of_contact
        );
    }
    let t = Instant::now();
    let rc = analysis::receptance(
        &site.track,
        SupportPoint::MidSpan,
        &analysis::default_frequencies_hz(),
    )?;
    println!(
        "receptance {:?} pp {:?} analytic {:?}",
        t.elapsed(),
        rc.pinned_pinned_hz,
        rc.pinned_pinned_analytic_hz
    );
    println!(
        "static mid {:e} over {:e}",
        analysis::static_deflection_m(&site.track, SupportPoint::MidSpan, 100e3, 0.04)?,
        analysis::static_deflection_m(&site.track, SupportPoint::OverSleeper, 100e3, 0.04)?
    );
    Ok(())
}
