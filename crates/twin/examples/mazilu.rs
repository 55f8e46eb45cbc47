//! Mazilu 2007 case (rounded flat 60 x 0.35 mm, 24 m/s) on the railFE track with the railFE
//! vehicle and with heavier wheel loads, for context on the deviation from 196.5 / 211 kN.
use flatd_twin::*;
use flatd_types::{FlatShape, FlatSpec};
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let track = flatd_types::load_track("config/tracks/uic60-railfe.toml")?;
    let flat = FlatSpec {
        shape: FlatShape::Rounded,
        length_m: 0.06,
        depth_m: Some(0.35e-3),
        angle_rad: 0.0,
    };
    for (load, mass) in [
        (None, None),
        (Some(100e3), None),
        (Some(100e3), Some(900.0)),
    ] {
        for at in [SupportPoint::MidSpan, SupportPoint::OverSleeper] {
            let mut req = ImpactRequest::new(track.clone(), flat, 24.0, at);
            if let Some(l) = load {
                req.static_load_n = l;
            }
            if let Some(m) = mass {
                req.unsprung_mass_kg = m;
            }
            let r = impact(&req)?;
            println!(
                "W {:.1} kN m_u {:.0} kg {at:?}: peak {:.1} kN ratio {:.3} lost {}",
                req.static_load_n / 1e3,
                req.unsprung_mass_kg,
                r.peak_contact_force_n / 1e3,
                r.load_ratio,
                r.loss_of_contact
            );
        }
    }
    Ok(())
}
