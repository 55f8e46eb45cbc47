//! `flatd twin impact` and `flatd twin receptance`: single-wheel impact and track receptance
//! computations of the digital twin, printed as JSON or as a short summary.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Subcommand, ValueEnum};
use flatd_twin::{analysis::default_frequencies_hz, ImpactRequest, SupportPoint};
use flatd_types::{FlatShape, FlatSpec};

/// Where along a bay.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum At {
    /// Half-way between two sleepers.
    MidSpan,
    /// Over a sleeper.
    OverSleeper,
}

impl From<At> for SupportPoint {
    fn from(a: At) -> Self {
        match a {
            At::MidSpan => SupportPoint::MidSpan,
            At::OverSleeper => SupportPoint::OverSleeper,
        }
    }
}

/// Flat shape on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Shape {
    /// A fresh chord flat (depth from length and radius unless given).
    New,
    /// A worn, rounded flat.
    Rounded,
}

/// Twin commands.
#[derive(Subcommand, Debug)]
pub enum TwinCmd {
    /// Peak contact force of one wheel-flat impact.
    Impact {
        /// Track parameter file.
        #[arg(long)]
        track: PathBuf,
        /// Flat shape.
        #[arg(long, value_enum)]
        flat_shape: Shape,
        /// Flat length, mm.
        #[arg(long)]
        flat_length_mm: f64,
        /// Flat depth, mm (a new flat's depth follows from its length when omitted).
        #[arg(long)]
        flat_depth_mm: Option<f64>,
        /// Speed, m/s.
        #[arg(long)]
        speed_mps: f64,
        /// Where the impact lands.
        #[arg(long, value_enum, default_value = "mid-span")]
        impact_at: At,
        /// Unsprung mass, kg (default: railFE's coach, 592 kg).
        #[arg(long)]
        unsprung_mass_kg: Option<f64>,
        /// Static wheel load, N (default: railFE's coach, 60.9 kN).
        #[arg(long)]
        static_load_n: Option<f64>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Include the contact-force trace in the JSON.
        #[arg(long)]
        trace: bool,
    },
    /// Point receptance of the track and its pinned-pinned peaks.
    Receptance {
        /// Track parameter file.
        #[arg(long)]
        track: PathBuf,
        /// Where the load and response are.
        #[arg(long, value_enum, default_value = "mid-span")]
        at: At,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Runs a twin command.
pub fn run(cmd: TwinCmd) -> anyhow::Result<ExitCode> {
    match cmd {
        TwinCmd::Impact {
            track,
            flat_shape,
            flat_length_mm,
            flat_depth_mm,
            speed_mps,
            impact_at,
            unsprung_mass_kg,
            static_load_n,
            json,
            trace,
        } => {
            let track = flatd_types::load_track(&track)?;
            if matches!(flat_shape, Shape::Rounded) && flat_depth_mm.is_none() {
                anyhow::bail!("--flat-depth-mm is required for a rounded flat (length and depth are independent)");
            }
            let flat = FlatSpec {
                shape: match flat_shape {
                    Shape::New => FlatShape::New,
                    Shape::Rounded => FlatShape::Rounded,
                },
                length_m: flat_length_mm * 1e-3,
                depth_m: flat_depth_mm.map(|d| d * 1e-3),
                angle_rad: 0.0,
            };
            let mut req = ImpactRequest::new(track, flat, speed_mps, impact_at.into());
            if let Some(m) = unsprung_mass_kg {
                req.unsprung_mass_kg = m;
            }
            if let Some(p) = static_load_n {
                req.static_load_n = p;
            }
            let mut rep = flatd_twin::impact(&req)?;
            if !trace {
                rep.contact_force_trace_n.clear();
            }
            if json {
                println!("{}", serde_json::to_string(&rep)?);
            } else {
                println!(
                    "peak contact force {:.1} kN, static {:.1} kN, load ratio {:.3}, loss of contact: {}, impact at x = {:.3} m",
                    rep.peak_contact_force_n / 1e3,
                    rep.static_contact_force_n / 1e3,
                    rep.load_ratio,
                    if rep.loss_of_contact { "yes" } else { "no" },
                    rep.impact_position_m
                );
            }
        }
        TwinCmd::Receptance { track, at, json } => {
            let track = flatd_types::load_track(&track)?;
            let r = flatd_twin::receptance(&track, at.into(), &default_frequencies_hz())?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "pinned-pinned peaks {:.0} Hz and {:.0} Hz (analytic free rail {:.0} / {:.0} Hz), {} frequencies",
                    r.pinned_pinned_hz[0],
                    r.pinned_pinned_hz[1],
                    r.pinned_pinned_analytic_hz[0],
                    r.pinned_pinned_analytic_hz[1],
                    r.frequencies_hz.len()
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
