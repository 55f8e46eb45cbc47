//! One-off analyses behind `flatd twin impact` and `flatd twin receptance`: a flat's impact at a
//! chosen support point on a uniform track, and the track's point receptance with its
//! pinned-pinned frequencies (FE peaks beside the analytic Timoshenko values).

use flatd_types::{FlatSpec, Side, TrackParams};
use rustfft::num_complex::Complex64;
use serde::{Deserialize, Serialize};

use crate::band::{BandLdl, SymBand};
use crate::sim::{SensorSpec, TrackLayout, TwinModel, TwinOptions, WheelRun};
use crate::track::{beam_of, check_track, TrackFe};
use crate::TwinError;

/// Where along a bay a load or response point lies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SupportPoint {
    /// Half-way between two sleepers.
    MidSpan,
    /// Over a sleeper centre.
    OverSleeper,
}

impl std::str::FromStr for SupportPoint {
    type Err = TwinError;
    /// Parses `mid-span` or `over-sleeper` (as on the command line).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mid-span" | "midspan" | "mid_span" => Ok(Self::MidSpan),
            "over-sleeper" | "oversleeper" | "over_sleeper" => Ok(Self::OverSleeper),
            other => Err(TwinError::InvalidParameter {
                parameter: "impact_at".into(),
                value: other.into(),
                reason: "\"mid-span\" or \"over-sleeper\"".into(),
            }),
        }
    }
}

/// Number of bays of the uniform track `impact` builds (zone), with the default margins around.
const IMPACT_BAYS: usize = 9;

/// A request for `flatd twin impact`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImpactRequest {
    /// Track parameters (uniform track at the nominal spacing).
    pub track: TrackParams,
    /// The flat (its angle is chosen by `impact`).
    pub flat: FlatSpec,
    /// Speed, m/s.
    pub speed_mps: f64,
    /// Where the impact should land.
    pub impact_at: SupportPoint,
    /// Unsprung mass, kg.
    pub unsprung_mass_kg: f64,
    /// Static wheel load, N.
    pub static_load_n: f64,
    /// Wheel radius, m.
    pub wheel_radius_m: f64,
    /// Hertz constant, N/m^1.5.
    pub hertz_constant_n_per_m1p5: f64,
    /// Numerical options.
    pub options: TwinOptions,
}

impl ImpactRequest {
    /// Default vehicle: railFE's EW IV Panorama coach (CyprienHoelzl/railFE,
    /// `VehicleModelAssembly.py`): unsprung mass 1184.3/2 = 592 kg; static wheel load from the
    /// sprung masses above one wheel (car body 37000/8 + bogie 3984/4 kg) plus the unsprung
    /// mass, times g: 60.9 kN. Wheel radius 0.46 m, C_H = 1e11 N/m^1.5 (railFE).
    pub fn new(
        track: TrackParams,
        flat: FlatSpec,
        speed_mps: f64,
        impact_at: SupportPoint,
    ) -> Self {
        let m_u = 1184.3 / 2.0;
        let load = (37000.0 / 8.0 + 3984.0 / 4.0 + m_u) * flatd_types::G_MPS2;
        Self {
            track,
            flat,
            speed_mps,
            impact_at,
            unsprung_mass_kg: m_u,
            static_load_n: load,
            wheel_radius_m: 0.46,
            hertz_constant_n_per_m1p5: 1.0e11,
            options: TwinOptions::default(),
        }
    }
}

/// Result of `flatd twin impact`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImpactReport {
    /// Peak contact force of the impact, N.
    pub peak_contact_force_n: f64,
    /// Static contact force (the static wheel load), N.
    pub static_contact_force_n: f64,
    /// Peak / static.
    pub load_ratio: f64,
    /// The wheel left the rail during the impact.
    pub loss_of_contact: bool,
    /// Wheel position at the peak, m (sleepers at multiples of the spacing from x = 0).
    pub impact_position_m: f64,
    /// Where the impact was aimed, m.
    pub target_position_m: f64,
    /// Speed, m/s.
    pub speed_mps: f64,
    /// Time step used, s.
    pub dt_s: f64,
    /// Contact force from 10 ms before to 10 ms after the peak at the output rate, N.
    pub contact_force_trace_n: Vec<f64>,
    /// Sample rate of the trace, Hz.
    pub trace_fs_hz: f64,
}

fn uniform_layout(track: &TrackParams, n_bays: usize, sensor_x_m: f64) -> TrackLayout {
    TrackLayout {
        track: track.clone(),
        zone_bays_m: vec![track.sleeper.spacing_m; n_bays],
        sensors: vec![SensorSpec {
            channel: 0,
            side: Side::Left,
            position_m: sensor_x_m,
            range_mps2: 1e9,
        }],
        fs_hz: 25_600.0,
        wheel_radius_m: 0.46,
        hertz_constant_n_per_m1p5: 1e11,
        unsprung_mass_kg: 600.0,
        static_load_n: 65e3,
    }
}

/// Simulates one flat wheel whose impact lands at mid-span or over a sleeper in the middle of a
/// uniform track. The flat angle is set so that the flat centre meets the target, the run is
/// repeated once with the angle shifted by the measured offset of the force peak from the
/// target, and that second run is reported.
pub fn impact(req: &ImpactRequest) -> Result<ImpactReport, TwinError> {
    check_track(&req.track)?;
    let s = req.track.sleeper.spacing_m;
    let mid = (IMPACT_BAYS / 2) as f64 * s;
    let target = match req.impact_at {
        SupportPoint::MidSpan => mid + 0.5 * s,
        SupportPoint::OverSleeper => mid + s,
    };
    let layout = uniform_layout(&req.track, IMPACT_BAYS, mid + 0.5 * s);
    let model = TwinModel::from_layout(&layout, &req.options)?;
    let r = req.wheel_radius_m;
    if !(r.is_finite() && r > 0.0) {
        return Err(TwinError::invalid("wheel_radius_m", r, "must be above 0"));
    }
    let mut run = WheelRun {
        side: Side::Left,
        direction: 1,
        speed_mps: req.speed_mps,
        static_load_n: req.static_load_n,
        unsprung_mass_kg: req.unsprung_mass_kg,
        wheel_radius_m: r,
        hertz_constant_n_per_m1p5: req.hertz_constant_n_per_m1p5,
        flat: Some(FlatSpec {
            angle_rad: target / r,
            ..req.flat
        }),
        t_at_origin_ns: 0,
        grid_t0_ns: 0,
        roughness: None,
    };
    let nearest = |res: &crate::sim::WheelResult| {
        res.impacts
            .iter()
            .min_by(|a, b| {
                (a.position_m - target)
                    .abs()
                    .total_cmp(&(b.position_m - target).abs())
            })
            .copied()
            .ok_or_else(|| TwinError::Numerical("no impact found".into()))
    };
    let first = model.run_wheel(&run)?;
    let i1 = nearest(&first)?;
    let shift = i1.position_m - target;
    run.flat = Some(FlatSpec {
        angle_rad: (target - shift) / r,
        ..req.flat
    });
    let res = model.run_wheel(&run)?;
    let imp = nearest(&res)?;
    // Loss of contact around the impact.
    let k_peak = ((imp.t_ns - res.t0_ns) as f64 * 1e-9 * res.fs_hz).round() as i64;
    let span = (0.010 * res.fs_hz) as i64;
    let lo = (k_peak - span).max(0) as usize;
    let hi = ((k_peak + span).max(0) as usize).min(res.contact_force_n.len());
    let trace: Vec<f64> = res.contact_force_n[lo..hi].to_vec();
    let lost = trace.iter().any(|&f| f <= 0.0) || res.loss_of_contact;
    Ok(ImpactReport {
        peak_contact_force_n: imp.peak_contact_force_n,
        static_contact_force_n: req.static_load_n,
        load_ratio: imp.peak_contact_force_n / req.static_load_n,
        loss_of_contact: lost,
        impact_position_m: imp.position_m,
        target_position_m: target,
        speed_mps: req.speed_mps,
        dt_s: model.dt_s(),
        contact_force_trace_n: trace,
        trace_fs_hz: res.fs_hz,
    })
}

/// Result of `flatd twin receptance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Receptance {
    /// Frequencies, Hz.
    pub frequencies_hz: Vec<f64>,
    /// Magnitude of the point receptance, m/N.
    pub receptance_m_per_n: Vec<f64>,
    /// Phase, rad.
    pub phase_rad: Vec<f64>,
    /// Where: mid-span or over a sleeper.
    pub at: SupportPoint,
    /// Pinned-pinned frequencies from the FE track: the first at the mid-span receptance peak,
    /// the second at the quarter-span peak (mid-span is a node of that mode), Hz.
    pub pinned_pinned_hz: [f64; 2],
    /// Free-rail Timoshenko pinned-pinned frequencies for the nominal spacing, Hz.
    pub pinned_pinned_analytic_hz: [f64; 2],
}

/// Default frequency grid: 20 Hz to 5 kHz in 10 Hz steps.
pub fn default_frequencies_hz() -> Vec<f64> {
    (2..=500).map(|k| k as f64 * 10.0).collect()
}

/// Pinned-pinned frequency of mode `n` (wavelength 2 s / n) of a free Timoshenko rail over
/// spacing `s`: the lower root of
/// EI k^4 - rhoA w^2 - rhoI (1 + E/(kappa G)) k^2 w^2 + rho^2 I/(kappa G) w^4 = 0, k = n pi / s.
pub fn pinned_pinned_analytic_hz(track: &TrackParams, n: u32) -> f64 {
    let r = &track.rail;
    let k = n as f64 * std::f64::consts::PI / track.sleeper.spacing_m;
    let ei = r.youngs_modulus_pa * r.second_moment_m4;
    let rho_a = r.density_kg_m3 * r.area_m2;
    let rho_i = r.density_kg_m3 * r.second_moment_m4;
    let kg = r.shear_coefficient * r.shear_modulus_pa;
    let a = r.density_kg_m3 * rho_i / kg;
    let b = -(rho_a + rho_i * (1.0 + r.youngs_modulus_pa / kg) * k * k);
    let c = ei * k.powi(4);
    let w2 = (-b - (b * b - 4.0 * a * c).sqrt()) / (2.0 * a);
    w2.sqrt() / (2.0 * std::f64::consts::PI)
}

/// Number of bays of the receptance track.
const RECEPTANCE_BAYS: usize = 60;

/// Point receptance of a uniform track of `track` (60 bays, free ends) at mid-span or over a
/// sleeper in its middle, with the validated mesh (elements of at most 0.04 m).
pub fn receptance(
    track: &TrackParams,
    at: SupportPoint,
    freqs_hz: &[f64],
) -> Result<Receptance, TwinError> {
    receptance_with_mesh(track, at, freqs_hz, TwinOptions::default().element_length_m)
}

/// [`receptance`] with a chosen element length, m.
pub fn receptance_with_mesh(
    track: &TrackParams,
    at: SupportPoint,
    freqs_hz: &[f64],
    element_length_m: f64,
) -> Result<Receptance, TwinError> {
    check_track(track)?;
    for (i, &f) in freqs_hz.iter().enumerate() {
        if !(f.is_finite() && f > 0.0 && f < 100e3) {
            return Err(TwinError::invalid(
                &format!("frequencies_hz[{i}]"),
                f,
                "allowed above 0 to 100 kHz",
            ));
        }
    }
    let s = track.sleeper.spacing_m;
    let sleepers: Vec<f64> = (0..=RECEPTANCE_BAYS).map(|k| k as f64 * s).collect();
    let fe = TrackFe::build(track, &sleepers, element_length_m)?;
    let mid = (RECEPTANCE_BAYS / 2) as f64 * s;
    let x = match at {
        SupportPoint::MidSpan => mid + 0.5 * s,
        SupportPoint::OverSleeper => mid,
    };
    let point = |f: f64, xp: f64| -> Result<Complex64, TwinError> { point_receptance(&fe, f, xp) };
    let mut mag = Vec::with_capacity(freqs_hz.len());
    let mut ph = Vec::with_capacity(freqs_hz.len());
    for &f in freqs_hz {
        let r = point(f, x)?;
        mag.push(r.norm());
        ph.push(r.arg());
    }
    let an = [
        pinned_pinned_analytic_hz(track, 1),
        pinned_pinned_analytic_hz(track, 2),
    ];
    let peak = |f_an: f64, xp: f64| -> Result<f64, TwinError> {
        let (lo, hi) = (0.8 * f_an, 1.35 * f_an);
        let n = 200;
        let mut best = (lo, 0.0);
        for i in 0..=n {
            let f = lo + (hi - lo) * i as f64 / n as f64;
            let m = point(f, xp)?.norm();
            if m > best.1 {
                best = (f, m);
            }
        }
        // Parabolic refinement on the three points around the best.
        let h = (hi - lo) / n as f64;
        let (f0, f1, f2) = (best.0 - h, best.0, best.0 + h);
        let (m0, m1, m2) = (point(f0, xp)?.norm(), best.1, point(f2, xp)?.norm());
        let den = m0 - 2.0 * m1 + m2;
        Ok(if den < 0.0 {
            f1 + 0.5 * h * (m0 - m2) / den
        } else {
            f1
        })
    };
    let pp1 = peak(an[0], mid + 0.5 * s)?;
    let pp2 = peak(an[1], mid + 0.25 * s)?;
    Ok(Receptance {
        frequencies_hz: freqs_hz.to_vec(),
        receptance_m_per_n: mag,
        phase_rad: ph,
        at,
        pinned_pinned_hz: [pp1, pp2],
        pinned_pinned_analytic_hz: an,
    })
}

/// The FE track's complex dynamic stiffness `K + i w C - w^2 M` at `f_hz` (complex
/// symmetric; also the strike-force transfer's, `flatd_offline::strike`).
pub fn dynamic_stiffness(fe: &TrackFe, f_hz: f64) -> SymBand<Complex64> {
    let w = 2.0 * std::f64::consts::PI * f_hz;
    let mut d = SymBand::<Complex64>::map_from(&fe.k, |v| Complex64::new(v, 0.0));
    d.axpy(
        Complex64::new(-w * w, 0.0),
        &SymBand::map_from(&fe.m, |v| Complex64::new(v, 0.0)),
    );
    d.axpy(
        Complex64::new(0.0, w),
        &SymBand::map_from(&fe.c, |v| Complex64::new(v, 0.0)),
    );
    d
}

/// Complex point receptance of the FE track at `x_m`, m/N.
fn point_receptance(fe: &TrackFe, f_hz: f64, x_m: f64) -> Result<Complex64, TwinError> {
    let d = dynamic_stiffness(fe, f_hz);
    let ldl = BandLdl::new(&d).map_err(|e| {
        TwinError::Numerical(format!(
            "dynamic stiffness singular at DOF {} at {f_hz} Hz",
            e.row
        ))
    })?;
    let p = fe
        .locate(x_m)
        .ok_or_else(|| TwinError::invalid("x_m", x_m, "outside the track"))?;
    let (dofs, wts) = fe.weights(p);
    let mut rhs = vec![Complex64::new(0.0, 0.0); fe.n_dof];
    for k in 0..4 {
        rhs[dofs[k]] += Complex64::new(wts[k], 0.0);
    }
    ldl.solve_in_place(&mut rhs);
    let mut r = Complex64::new(0.0, 0.0);
    for k in 0..4 {
        r += rhs[dofs[k]] * wts[k];
    }
    Ok(r)
}

/// Static point-load deflection of the FE track of `track` at `x` in the middle of a uniform
/// track, m (helper for validation).
pub fn static_deflection_m(
    track: &TrackParams,
    at: SupportPoint,
    force_n: f64,
    element_length_m: f64,
) -> Result<f64, TwinError> {
    let s = track.sleeper.spacing_m;
    let sleepers: Vec<f64> = (0..=RECEPTANCE_BAYS).map(|k| k as f64 * s).collect();
    let fe = TrackFe::build(track, &sleepers, element_length_m)?;
    let mid = (RECEPTANCE_BAYS / 2) as f64 * s;
    let x = match at {
        SupportPoint::MidSpan => mid + 0.5 * s,
        SupportPoint::OverSleeper => mid,
    };
    let _ = beam_of(track);
    let r = point_receptance_static(&fe, x)?;
    Ok(force_n * r)
}

fn point_receptance_static(fe: &TrackFe, x_m: f64) -> Result<f64, TwinError> {
    let ldl = BandLdl::new(&fe.k)
        .map_err(|e| TwinError::Numerical(format!("stiffness singular at DOF {}", e.row)))?;
    let p = fe
        .locate(x_m)
        .ok_or_else(|| TwinError::invalid("x_m", x_m, "outside the track"))?;
    let (dofs, wts) = fe.weights(p);
    let mut rhs = vec![0.0; fe.n_dof];
    for k in 0..4 {
        rhs[dofs[k]] += wts[k];
    }
    ldl.solve_in_place(&mut rhs);
    Ok((0..4).map(|k| rhs[dofs[k]] * wts[k]).sum::<f64>() + fe.local_flexibility(p))
}
