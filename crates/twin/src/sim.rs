//! One wheel rolling over one rail: the track model built and factorised once per site
//! ([`TwinModel`]), implicit Newmark time integration (average acceleration) with a scalar
//! Newton solve of the Hertz contact each step, flats through the wheel-centre trajectory,
//! roughness, and rail acceleration at the sensors decimated to the site rate.

use flatd_types::{FlatSpec, ImpactTruth, Side, Site, TrackParams};
use serde::{Deserialize, Serialize};

use crate::band::BandLdl;
use crate::element::GAUSS4;
use crate::track::{RailPoint, TrackFe};
use crate::wheel::{FlatProfile, Roughness, RoughnessSpec};
use crate::TwinError;

/// How the contact force is applied to the rail elements.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum MovingLoad {
    /// Point load through the element shape functions only (shows the element-passing artefact).
    Point,
    /// Point load plus the local deflection of the loaded element (Blanco et al. 2019): the
    /// contact sees the exact static Timoshenko deflection wherever it is in an element.
    PointCorrected,
    /// Load spread uniformly over the contact patch (no local correction).
    Patch {
        /// Half length of the patch, m (Hertz patch of a 0.46 m wheel: about 5 mm).
        half_length_m: f64,
    },
    /// Load spread uniformly over the contact patch, plus the local deflection of the loaded
    /// element(s) for the contact compliance: smooth rail response under the passing wheel and
    /// no element-passing ripple. The default, with a 6 mm half length (Hertz patch semi-axis
    /// of a 0.46 m wheel on a UIC60 head at 60-100 kN is about 6 mm).
    PatchCorrected {
        /// Half length of the patch, m.
        half_length_m: f64,
    },
    /// Load spread over `x +- half_length_m` as a raised cosine (Hann window), integrated
    /// exactly against the shape functions of every element it covers, plus the clamped-element
    /// local deflection under the window seen through the same window (the exact static
    /// Timoshenko deflection, as `PatchCorrected`). The nodal loads then vary smoothly as the
    /// wheel crosses a node, which removes the ripple the uniform patch leaves at the harmonics
    /// of speed / element length: in the rail acceleration of a smooth wheel at 25 m/s, 5.9
    /// m^2/s^4 in 3-10 kHz with `PatchCorrected`, 120 times the power of 0.3 m/s^2 sensor
    /// noise there, against 7e-4 with a 10 mm half length (`docs/validation.md`). 10 mm gives
    /// the window the second moment of the 12 mm uniform patch (b = 1.6 a). Opt-in for now: the
    /// shipped correction tables and model were derived with `PatchCorrected`.
    Spread {
        /// Half length of the window, m (10 mm: the spread of a 6 mm Hertz semi-axis).
        half_length_m: f64,
    },
}

/// Numerical options of the twin. `Default` is the validated set (see `docs/validation.md`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TwinOptions {
    /// Largest time step, s. The step used is 1 / (fs * n) with the smallest integer n that
    /// keeps it at or below this, so that output samples fall on steps.
    pub dt_s: f64,
    /// Largest rail element length, m (pad edges and sleeper centres always fall on nodes).
    pub element_length_m: f64,
    /// The wheel runs from this many nominal bays before the instrumented zone to as many after.
    pub bays_before_after: usize,
    /// Extra nominal bays of track beyond the wheel's run at each end (free rail ends).
    pub margin_bays: usize,
    /// How the moving contact force enters the rail.
    pub moving_load: MovingLoad,
    /// Low-pass the rail acceleration before decimating to the site rate (Blackman-windowed
    /// sinc, -6 dB at 0.45 fs, about -70 dB from 0.5 fs): stands for the logger's anti-alias
    /// filter. Off: point samples, aliasing whatever lies above the Nyquist frequency.
    pub anti_alias: bool,
    /// Worker threads for whole-train simulation.
    pub threads: usize,
}

impl Default for TwinOptions {
    fn default() -> Self {
        Self {
            dt_s: 1.0 / (4.0 * 25_600.0),
            element_length_m: 0.04,
            bays_before_after: 4,
            margin_bays: 6,
            moving_load: MovingLoad::PatchCorrected {
                half_length_m: 0.006,
            },
            anti_alias: true,
            threads: 2,
        }
    }
}

/// One accelerometer of the layout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorSpec {
    /// Channel in the recording.
    pub channel: usize,
    /// Rail.
    pub side: Side,
    /// Position along the track, m.
    pub position_m: f64,
    /// Range, +- m/s^2 (saturation).
    pub range_mps2: f64,
}

/// What the twin needs of a site: track, instrumented bays, sensors, sample rate and vehicle
/// defaults. Built from a [`Site`] or by hand (for `impact` / `receptance`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackLayout {
    /// Track parameters.
    pub track: TrackParams,
    /// Bays of the instrumented zone from x = 0, m.
    pub zone_bays_m: Vec<f64>,
    /// Sensors.
    pub sensors: Vec<SensorSpec>,
    /// Output sample rate, Hz.
    pub fs_hz: f64,
    /// Default wheel radius, m.
    pub wheel_radius_m: f64,
    /// Default Hertz constant, N/m^1.5.
    pub hertz_constant_n_per_m1p5: f64,
    /// Default unsprung mass per wheel, kg.
    pub unsprung_mass_kg: f64,
    /// Default static wheel load, N.
    pub static_load_n: f64,
}

impl TrackLayout {
    /// The layout of a validated site.
    pub fn from_site(site: &Site) -> Self {
        Self {
            track: site.track.clone(),
            zone_bays_m: site.bays_m.clone(),
            sensors: site
                .sensors
                .iter()
                .map(|s| SensorSpec {
                    channel: s.channel,
                    side: s.rail,
                    position_m: s.position_m,
                    range_mps2: s.range_mps2,
                })
                .collect(),
            fs_hz: site.fs_hz,
            wheel_radius_m: site.vehicle.wheel_radius_m,
            hertz_constant_n_per_m1p5: site.vehicle.hertz_constant_n_per_m1p5,
            unsprung_mass_kg: site.vehicle.unsprung_mass_kg,
            static_load_n: site.vehicle.static_load_n,
        }
    }

    /// Zone length, m.
    pub fn zone_m(&self) -> f64 {
        self.zone_bays_m.iter().sum()
    }
}

/// One wheel's passage over its rail.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WheelRun {
    /// Rail.
    pub side: Side,
    /// +1 in the site's positive x direction, -1 against it.
    pub direction: i8,
    /// Speed, m/s (constant).
    pub speed_mps: f64,
    /// Static wheel load (primary-suspension preload plus unsprung weight), N.
    pub static_load_n: f64,
    /// Unsprung mass (half a wheelset), kg.
    pub unsprung_mass_kg: f64,
    /// Wheel radius, m.
    pub wheel_radius_m: f64,
    /// Hertz constant, N/m^1.5.
    pub hertz_constant_n_per_m1p5: f64,
    /// The flat, if any. Its `angle_rad` is the angle of the flat centre ahead of the contact
    /// point, in the sense of rolling, when the wheel enters the instrumented zone (x = 0 going
    /// +x, x = zone end going -x): the first strike lands `radius * angle` into the zone.
    pub flat: Option<FlatSpec>,
    /// Time the wheel passes x = 0, ns.
    pub t_at_origin_ns: i64,
    /// Output samples lie at `grid_t0_ns + k * 1e9 / fs` (k integer), so that wheels superpose.
    pub grid_t0_ns: i64,
    /// Combined wheel/rail roughness, if any.
    pub roughness: Option<RoughnessSpec>,
}

/// One wheel's simulated signals and truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WheelResult {
    /// Time of the first output sample, ns.
    pub t0_ns: i64,
    /// Index of the first sample on the grid of [`WheelRun::grid_t0_ns`].
    pub first_sample: i64,
    /// Output sample rate, Hz.
    pub fs_hz: f64,
    /// Contact force at the output samples, N (point samples of the fine solution).
    pub contact_force_n: Vec<f64>,
    /// Rail vertical acceleration at the sensors of this rail, m/s^2 (downward positive), one
    /// vector per sensor in channel order.
    pub accel_mps2: Vec<Vec<f32>>,
    /// Channels of `accel_mps2`.
    pub sensor_channels: Vec<usize>,
    /// Every strike of the flat during the run (inside and outside the zone).
    pub impacts: Vec<ImpactTruth>,
    /// Peak contact force over the instrumented zone, N: the largest impact peak landing in the
    /// zone for a flat wheel, the largest force while in the zone otherwise.
    pub peak_contact_force_n: f64,
    /// `peak_contact_force_n / static_load_n`.
    pub load_ratio: f64,
    /// Static load, N.
    pub static_load_n: f64,
    /// Mean contact force while in the zone, N.
    pub mean_contact_force_n: f64,
    /// The wheel left the rail at some step.
    pub loss_of_contact: bool,
    /// Speed, m/s.
    pub speed_mps: f64,
    /// Direction.
    pub direction: i8,
    /// Time the wheel passes x = 0, ns.
    pub t_at_origin_ns: i64,
}

impl WheelResult {
    /// Time of output sample `k`, ns.
    pub fn time_ns(&self, k: usize) -> i64 {
        self.t0_ns + (k as f64 * 1e9 / self.fs_hz).round() as i64
    }

    /// Wheel position along the track at `t_ns`, site coordinates, m.
    pub fn wheel_position_m(&self, t_ns: i64) -> f64 {
        self.direction as f64 * self.speed_mps * (t_ns - self.t_at_origin_ns) as f64 * 1e-9
    }
}

/// The twin of one site: FE track and factorisations, built once.
#[derive(Debug, Clone)]
pub struct TwinModel {
    layout: TrackLayout,
    opts: TwinOptions,
    fe: TrackFe,
    steps_per_sample: usize,
    dt_s: f64,
    keff: BandLdl<f64>,
    kstat: BandLdl<f64>,
    /// Envelope of the mass matrix (see `band`).
    m_env: Vec<usize>,
    sensors: Vec<(SensorSpec, [usize; 4], [f64; 4])>,
    aa_taps: Vec<f64>,
    /// Columns of the inverse effective matrix for the rail DOFs the wheel can load:
    /// column `d` at `(d - kinv_lo) * n_dof`.
    kinv: Vec<f64>,
    kinv_lo: usize,
    kinv_hi: usize,
    /// Support of each inverse column: entries outside are below 1e-13 of the column's peak.
    kinv_support: Vec<(usize, usize)>,
    /// Damping matrix as symmetric-expanded sparse rows (it is zero outside the pads).
    c_rows: Vec<(usize, Vec<(usize, f64)>)>,
    zone_m: f64,
    /// Wheel run in distance from zone entry: (start, end), m.
    run_s_m: (f64, f64),
}

/// Most DOFs a load vector touches: eight nodes, i.e. a spread over up to seven elements.
const LV_CAP: usize = 16;

/// Up to [`LV_CAP`] (DOF, weight) entries of a contact load vector.
#[derive(Debug, Clone, Copy)]
struct LoadVec {
    n: usize,
    dofs: [usize; LV_CAP],
    w: [f64; LV_CAP],
    flex: f64,
}

impl LoadVec {
    fn push(&mut self, dof: usize, w: f64) {
        for k in 0..self.n {
            if self.dofs[k] == dof {
                self.w[k] += w;
                return;
            }
        }
        self.dofs[self.n] = dof;
        self.w[self.n] = w;
        self.n += 1;
    }
    fn dot(&self, x: &[f64]) -> f64 {
        (0..self.n).map(|k| self.w[k] * x[self.dofs[k]]).sum()
    }
}

impl TwinModel {
    /// Builds the model of a validated site.
    pub fn new(site: &Site, opts: &TwinOptions) -> Result<Self, TwinError> {
        Self::from_layout(&TrackLayout::from_site(site), opts)
    }

    /// Builds the model of a layout: checks every parameter, meshes, assembles, factorises.
    pub fn from_layout(layout: &TrackLayout, opts: &TwinOptions) -> Result<Self, TwinError> {
        crate::track::check_track(&layout.track)?;
        if !(layout.fs_hz.is_finite() && layout.fs_hz >= 1000.0 && layout.fs_hz <= 200_000.0) {
            return Err(TwinError::invalid(
                "site.sample_rate_hz",
                layout.fs_hz,
                "allowed 1000 to 200000 Hz",
            ));
        }
        if !(opts.dt_s.is_finite() && opts.dt_s > 1e-7 && opts.dt_s <= 1.0 / layout.fs_hz) {
            return Err(TwinError::invalid(
                "dt_s",
                opts.dt_s,
                "allowed 1e-7 s to one sample period",
            ));
        }
        if opts.bays_before_after == 0 || opts.bays_before_after > 50 {
            return Err(TwinError::invalid(
                "bays_before_after",
                opts.bays_before_after as f64,
                "allowed 1 to 50",
            ));
        }
        if opts.margin_bays > 200 {
            return Err(TwinError::invalid(
                "margin_bays",
                opts.margin_bays as f64,
                "allowed 0 to 200",
            ));
        }
        if let MovingLoad::Patch { half_length_m }
        | MovingLoad::PatchCorrected { half_length_m }
        | MovingLoad::Spread { half_length_m } = opts.moving_load
        {
            if !(half_length_m > 0.0 && half_length_m <= 0.05) {
                return Err(TwinError::invalid(
                    "moving_load.half_length_m",
                    half_length_m,
                    "allowed above 0 to 0.05 m",
                ));
            }
        }
        let wp = layout.track.pad.width_m;
        if layout.zone_bays_m.is_empty() {
            return Err(TwinError::invalid("track.bays_m", 0.0, "at least one bay"));
        }
        for (i, &b) in layout.zone_bays_m.iter().enumerate() {
            if !(b.is_finite() && b > wp && b <= 2.0) {
                return Err(TwinError::invalid(
                    &format!("track.bays_m[{i}]"),
                    b,
                    &format!("spacing must exceed the pad width {wp} m (and be at most 2 m)"),
                ));
            }
        }
        let s_nom = layout.track.sleeper.spacing_m;
        let nb = opts.bays_before_after + opts.margin_bays;
        let zone_m = layout.zone_m();
        let mut sleepers: Vec<f64> = (1..=nb).rev().map(|k| -(k as f64) * s_nom).collect();
        let mut x = 0.0;
        sleepers.push(0.0);
        for b in &layout.zone_bays_m {
            x += b;
            sleepers.push(x);
        }
        for k in 1..=nb {
            sleepers.push(zone_m + k as f64 * s_nom);
        }
        // Voided / hanging sleepers of the zone: zone sleeper i is FE sleeper nb + i.
        let mut ballast_factors = vec![1.0; sleepers.len()];
        for (i, sup) in layout.track.supports.iter().enumerate() {
            if sup.sleeper > layout.zone_bays_m.len() {
                return Err(TwinError::invalid(
                    &format!("supports[{i}].sleeper"),
                    sup.sleeper as f64,
                    &format!("zone sleepers are 0 to {}", layout.zone_bays_m.len()),
                ));
            }
            ballast_factors[nb + sup.sleeper] = sup.ballast_factor;
        }
        let fe = TrackFe::build_supported(
            &layout.track,
            &sleepers,
            opts.element_length_m,
            &ballast_factors,
        )?;
        if let MovingLoad::Spread { half_length_m } = opts.moving_load {
            // The window must fit the load vector: at most LV_CAP / 2 - 1 elements under it.
            let shortest = fe.elems.iter().map(|e| e.l_m).fold(f64::INFINITY, f64::min);
            let most = (LV_CAP / 2 - 1) as f64;
            if 2.0 * half_length_m / shortest + 2.0 > most {
                return Err(TwinError::invalid(
                    "moving_load.half_length_m",
                    half_length_m,
                    &format!(
                        "the spread may cover at most {most} rail elements; the shortest is \
                         {shortest:.4} m (allowed up to {:.4} m)",
                        0.5 * (most - 2.0) * shortest
                    ),
                ));
            }
        }
        let run_half = opts.bays_before_after as f64 * s_nom;
        let run_s_m = (-run_half, zone_m + run_half);
        let mut sensors = Vec::new();
        for s in &layout.sensors {
            if !(s.position_m.is_finite() && s.position_m >= run_s_m.0 && s.position_m <= run_s_m.1)
            {
                return Err(TwinError::invalid(
                    &format!("sensors[channel {}].position_m", s.channel),
                    s.position_m,
                    &format!(
                        "sensor outside the model: allowed {} to {} m",
                        run_s_m.0, run_s_m.1
                    ),
                ));
            }
            let p = fe.locate(s.position_m).ok_or_else(|| {
                TwinError::invalid("sensor.position_m", s.position_m, "outside the rail")
            })?;
            let (d, w) = fe.weights(p);
            sensors.push((*s, d, w));
        }
        sensors.sort_by_key(|s| s.0.channel);
        let period = 1.0 / layout.fs_hz;
        let steps_per_sample = ((period / opts.dt_s) - 1e-9).ceil().max(1.0) as usize;
        let dt_s = period / steps_per_sample as f64;
        let (a0, a1) = (4.0 / (dt_s * dt_s), 2.0 / dt_s);
        let mut keff = fe.k.clone();
        keff.axpy(a0, &fe.m);
        keff.axpy(a1, &fe.c);
        let keff = BandLdl::new(&keff).map_err(|e| {
            TwinError::Numerical(format!("effective matrix singular at DOF {}", e.row))
        })?;
        let kstat = BandLdl::new(&fe.k)
            .map_err(|e| TwinError::Numerical(format!("stiffness singular at DOF {}", e.row)))?;
        // Inverse columns for the DOFs under the wheel's run (plus a patch margin): each step then
        // needs one band solve (predictor and contact load together) instead of two.
        let (xa, xb) = (run_s_m.0 - 0.1, run_s_m.1 + 0.1);
        let mut kinv_lo = usize::MAX;
        let mut kinv_hi = 0usize;
        for e in &fe.elems {
            if e.x0_m + e.l_m >= xa && e.x0_m <= xb {
                kinv_lo = kinv_lo.min(e.dofs[0]);
                kinv_hi = kinv_hi.max(e.dofs[3]);
            }
        }
        let n = fe.n_dof;
        let mut kinv = vec![0.0; (kinv_hi + 1 - kinv_lo) * n];
        let mut kinv_support = Vec::with_capacity(kinv_hi + 1 - kinv_lo);
        for (c, d) in (kinv_lo..=kinv_hi).enumerate() {
            let col = &mut kinv[c * n..(c + 1) * n];
            col[d] = 1.0;
            keff.solve_in_place(col);
            let peak = col.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let lo = col
                .iter()
                .position(|x| x.abs() > 1e-13 * peak)
                .unwrap_or(d)
                .min(d);
            let hi = col
                .iter()
                .rposition(|x| x.abs() > 1e-13 * peak)
                .unwrap_or(d)
                .max(d);
            kinv_support.push((lo, hi));
        }
        let mut c_rows = Vec::new();
        for i in 0..n {
            let row: Vec<(usize, f64)> = (i.saturating_sub(fe.c.bw())..=(i + fe.c.bw()).min(n - 1))
                .filter_map(|j| {
                    let v = fe.c.get(i, j);
                    (v != 0.0).then_some((j, v))
                })
                .collect();
            if !row.is_empty() {
                c_rows.push((i, row));
            }
        }
        let m_env = fe.m.envelope();
        let aa_taps = if opts.anti_alias && steps_per_sample > 1 {
            design_lowpass(steps_per_sample)
        } else {
            vec![1.0]
        };
        Ok(Self {
            layout: layout.clone(),
            opts: *opts,
            fe,
            steps_per_sample,
            dt_s,
            keff,
            kstat,
            m_env,
            sensors,
            aa_taps,
            kinv,
            kinv_lo,
            kinv_hi,
            kinv_support,
            c_rows,
            zone_m,
            run_s_m,
        })
    }

    /// The layout.
    pub fn layout(&self) -> &TrackLayout {
        &self.layout
    }

    /// The options.
    pub fn options(&self) -> &TwinOptions {
        &self.opts
    }

    /// Time step used, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// The FE track.
    pub fn track_fe(&self) -> &TrackFe {
        &self.fe
    }

    /// Number of DOFs of the track.
    pub fn n_dof(&self) -> usize {
        self.fe.n_dof
    }

    /// The wheel's run, distance from zone entry (start, end), m.
    pub fn run_extent_m(&self) -> (f64, f64) {
        self.run_s_m
    }

    /// A run with the layout's vehicle defaults, no flat, no roughness, passing x = 0 at 0 ns.
    pub fn default_run(&self, side: Side, speed_mps: f64) -> WheelRun {
        WheelRun {
            side,
            direction: 1,
            speed_mps,
            static_load_n: self.layout.static_load_n,
            unsprung_mass_kg: self.layout.unsprung_mass_kg,
            wheel_radius_m: self.layout.wheel_radius_m,
            hertz_constant_n_per_m1p5: self.layout.hertz_constant_n_per_m1p5,
            flat: None,
            t_at_origin_ns: 0,
            grid_t0_ns: 0,
            roughness: None,
        }
    }

    /// Static rail deflection under a point load, m, at the load (static solve of the FE track).
    pub fn static_deflection_m(&self, x_m: f64, force_n: f64) -> Result<f64, TwinError> {
        let lv = self
            .load_vec(x_m)
            .ok_or_else(|| TwinError::invalid("x_m", x_m, "outside the rail"))?;
        let mut y = vec![0.0; self.fe.n_dof];
        for k in 0..lv.n {
            y[lv.dofs[k]] = lv.w[k];
        }
        self.kstat.solve_in_place(&mut y);
        Ok(force_n * (lv.dot(&y) + lv.flex))
    }

    fn load_vec(&self, x_m: f64) -> Option<LoadVec> {
        let mut lv = LoadVec {
            n: 0,
            dofs: [0; LV_CAP],
            w: [0.0; LV_CAP],
            flex: 0.0,
        };
        match self.opts.moving_load {
            MovingLoad::Point | MovingLoad::PointCorrected => {
                let p = self.fe.locate(x_m)?;
                let (d, w) = self.fe.weights(p);
                for k in 0..4 {
                    lv.push(d[k], w[k]);
                }
                if self.opts.moving_load == MovingLoad::PointCorrected {
                    lv.flex = self.fe.local_flexibility(p);
                }
            }
            MovingLoad::Patch { half_length_m } | MovingLoad::PatchCorrected { half_length_m } => {
                const NP: usize = 6;
                let mut pts = [RailPoint { elem: 0, xi: 0.0 }; NP];
                for (i, pt) in pts.iter_mut().enumerate() {
                    let xi = x_m - half_length_m + half_length_m * (2 * i + 1) as f64 / NP as f64;
                    *pt = self.fe.locate(xi)?;
                    let (d, w) = self.fe.weights(*pt);
                    for k in 0..4 {
                        lv.push(d[k], w[k] / NP as f64);
                    }
                }
                if matches!(self.opts.moving_load, MovingLoad::PatchCorrected { .. }) {
                    // Mean local deflection over the patch: each point's clamped-element
                    // flexibility, weighted by the share of the patch in the same element
                    // (the patch is short against an element, so G(x_i, x_j) ~ g(x_i)).
                    let mut flex = 0.0;
                    for p in &pts {
                        let share =
                            pts.iter().filter(|q| q.elem == p.elem).count() as f64 / NP as f64;
                        flex += self.fe.local_flexibility(*p) * share / NP as f64;
                    }
                    lv.flex = flex;
                }
            }
            MovingLoad::Spread { half_length_m: b } => {
                // The window's integral against each element's shape functions over the exact
                // part of the element it covers (two 4-point Gauss rules per part): the weights
                // follow the wheel smoothly, with no quadrature points of their own to pass.
                let (lo, hi) = (x_m - b, x_m + b);
                let first = self.fe.locate(lo)?.elem;
                self.fe.locate(hi)?;
                let (gp, gw) = GAUSS4;
                let mut total = 0.0;
                let mut flex = 0.0;
                for el in &self.fe.elems[first..] {
                    let (s0, s1) = (el.x0_m.max(lo), (el.x0_m + el.l_m).min(hi));
                    if s0 >= hi {
                        break;
                    }
                    if s1 <= s0 {
                        continue;
                    }
                    let half = 0.5 * (s1 - s0);
                    let mut q = [(0.0, 0.0); 8];
                    for (m, part) in [s0, s0 + half].into_iter().enumerate() {
                        for k in 0..4 {
                            let y = part + half * gp[k];
                            let density =
                                (1.0 + (std::f64::consts::PI * (y - x_m) / b).cos()) / (2.0 * b);
                            let wq = half * gw[k] * density;
                            total += wq;
                            let xi = ((y - el.x0_m) / el.l_m).clamp(0.0, 1.0);
                            q[4 * m + k] = (xi, wq);
                            let n = self.fe.beam.shape(el.l_m, xi);
                            for j in 0..4 {
                                lv.push(el.dofs[j], n[j] * wq);
                            }
                        }
                    }
                    // The local deflection of this element clamped at its nodes under its part
                    // of the window, seen through the same window (Blanco et al. 2019 for a
                    // distributed load): the nodal interpolation plus this term is the exact
                    // static Timoshenko deflection under the window.
                    let beam = &self.fe.beam;
                    let pts = q.map(|(xi, _)| beam.local_point(el.l_m, xi));
                    for (i, &(_, wa)) in q.iter().enumerate() {
                        flex += wa * wa * beam.local_flexibility_at(el.l_m, &pts[i]);
                        for (k, &(_, wb)) in q.iter().enumerate().skip(i + 1) {
                            flex += 2.0 * wa * wb * beam.local_green_at(el.l_m, &pts[i], &pts[k]);
                        }
                    }
                }
                lv.flex = flex / (total * total);
                // Unit total force exactly (the rule integrates the window to about 1e-4).
                for w in &mut lv.w[..lv.n] {
                    *w /= total;
                }
            }
        }
        Some(lv)
    }

    /// Inverse column `d` and the first index of its support: (slice over the support, start).
    fn kinv_col(&self, d: usize) -> Result<(&[f64], usize), TwinError> {
        if d < self.kinv_lo || d > self.kinv_hi {
            return Err(TwinError::Numerical(format!(
                "contact DOF {d} outside the wheel's run"
            )));
        }
        let n = self.fe.n_dof;
        let c = d - self.kinv_lo;
        let (lo, hi) = self.kinv_support[c];
        Ok((&self.kinv[c * n + lo..c * n + hi + 1], lo))
    }

    /// Checks a run's parameters, naming the first bad one.
    pub fn check_run(&self, r: &WheelRun) -> Result<(), TwinError> {
        if !(r.speed_mps.is_finite() && r.speed_mps >= 0.5 && r.speed_mps <= 100.0) {
            return Err(TwinError::invalid(
                "speed_mps",
                r.speed_mps,
                "allowed 0.5 to 100 m/s (a stopped wheel is not simulated)",
            ));
        }
        if r.direction != 1 && r.direction != -1 {
            return Err(TwinError::invalid(
                "direction",
                r.direction as f64,
                "+1 or -1",
            ));
        }
        if !(r.static_load_n.is_finite() && r.static_load_n >= 100.0 && r.static_load_n <= 1e6) {
            return Err(TwinError::invalid(
                "static_load_n",
                r.static_load_n,
                "allowed 100 N to 1 MN",
            ));
        }
        if !(r.unsprung_mass_kg.is_finite()
            && r.unsprung_mass_kg >= 10.0
            && r.unsprung_mass_kg <= 1e4)
        {
            return Err(TwinError::invalid(
                "unsprung_mass_kg",
                r.unsprung_mass_kg,
                "allowed 10 to 10000 kg",
            ));
        }
        if !(r.wheel_radius_m.is_finite() && r.wheel_radius_m >= 0.1 && r.wheel_radius_m <= 1.0) {
            return Err(TwinError::invalid(
                "wheel_radius_m",
                r.wheel_radius_m,
                "allowed 0.1 to 1 m",
            ));
        }
        if !(r.hertz_constant_n_per_m1p5.is_finite()
            && r.hertz_constant_n_per_m1p5 >= 1e9
            && r.hertz_constant_n_per_m1p5 <= 1e13)
        {
            return Err(TwinError::invalid(
                "hertz_constant_n_per_m1p5",
                r.hertz_constant_n_per_m1p5,
                "allowed 1e9 to 1e13",
            ));
        }
        if self.sensors.iter().all(|s| s.0.side != r.side) {
            return Err(TwinError::invalid(
                "side",
                r.side.index() as f64,
                "no sensor on this rail",
            ));
        }
        Ok(())
    }

    /// Simulates one wheel over its run (from `bays_before_after` bays before the zone to as many
    /// after), starting from static equilibrium.
    pub fn run_wheel(&self, run: &WheelRun) -> Result<WheelResult, TwinError> {
        let [r] = self.run_lanes::<1>([Some(run)]);
        r.unwrap_or_else(|| Err(TwinError::Numerical("wheel run not done".into())))
    }

    /// Simulates the wheels of `runs`, [`LANES`] at a time side by side on this thread (results
    /// in the order of `runs`). Each result is [`TwinModel::run_wheel`]'s bit for bit: the track
    /// is linear and the same for every wheel, so the wheels share its factorisation and step
    /// through it together, each in a lane of its own; only the contact is solved per wheel.
    /// The band kernels are bound by their dependency chains on one wheel, so side by side they
    /// cost little more than one (`benches/twin.rs`). Runs of similar length (speed) should go
    /// together, [`TwinModel::lane_groups`]: a lane whose run has ended idles to the longest.
    pub fn run_wheels(&self, runs: &[&WheelRun]) -> Vec<Result<WheelResult, TwinError>> {
        let mut out = Vec::with_capacity(runs.len());
        for chunk in runs.chunks(LANES) {
            let mut lanes: [Option<&WheelRun>; LANES] = [None; LANES];
            for (l, r) in chunk.iter().enumerate() {
                lanes[l] = Some(*r);
            }
            let res = self.run_lanes::<LANES>(lanes);
            for r in res.into_iter().take(chunk.len()) {
                out.push(
                    r.unwrap_or_else(|| Err(TwinError::Numerical("wheel run not done".into()))),
                );
            }
        }
        out
    }

    /// Indices into `runs` in groups for [`TwinModel::run_wheels`] on `threads` threads: the
    /// slowest (longest) runs first and runs of similar speed together, at most [`LANES`] a
    /// group and few enough that every thread gets a group.
    pub fn lane_groups(runs: &[WheelRun], threads: usize) -> Vec<Vec<usize>> {
        let mut idx: Vec<usize> = (0..runs.len()).collect();
        idx.sort_by(|&a, &b| runs[a].speed_mps.total_cmp(&runs[b].speed_mps));
        let size = LANES.min(runs.len().div_ceil(threads.max(1))).max(1);
        idx.chunks(size).map(<[usize]>::to_vec).collect()
    }

    /// Up to `L` wheels side by side (see [`TwinModel::run_wheels`]); `None` for an empty lane.
    fn run_lanes<const L: usize>(
        &self,
        runs: [Option<&WheelRun>; L],
    ) -> [Option<Result<WheelResult, TwinError>>; L] {
        let n = self.fe.n_dof;
        let dt = self.dt_s;
        let mut u = vec![[0.0; L]; n];
        let mut vel = vec![[0.0; L]; n];
        let mut acc = vec![[0.0; L]; n];
        let mut rhs = vec![[0.0; L]; n];
        let mut tmp = vec![[0.0; L]; n];
        let mut cv = vec![[0.0; L]; n];
        let mut out: [Option<Result<WheelResult, TwinError>>; L] = std::array::from_fn(|_| None);
        let mut lanes: [Option<Lane>; L] = std::array::from_fn(|_| None);
        for l in 0..L {
            if let Some(run) = runs[l] {
                match self.lane_start(run) {
                    Ok((lane, u0)) => {
                        for (ui, &v) in u.iter_mut().zip(&u0) {
                            ui[l] = v;
                        }
                        lanes[l] = Some(lane);
                    }
                    Err(e) => out[l] = Some(Err(e)),
                }
            }
        }
        let n_steps = lanes.iter().flatten().map(|s| s.n_steps).max().unwrap_or(0);
        let mut zp = [0.0; L];
        let mut force = [0.0; L];
        for j in 1..=n_steps {
            self.lanes_rhs_any([&u, &vel, &acc], &mut tmp, &mut cv, &mut rhs);
            for l in 0..L {
                let Some(lane) = lanes[l].as_mut() else {
                    continue;
                };
                if j > lane.n_steps {
                    continue;
                }
                match self.lane_contact(lane, j, &rhs, l) {
                    Ok((z, f, lv)) => {
                        zp[l] = z;
                        force[l] = f;
                        for k in 0..lv.n {
                            rhs[lv.dofs[k]][l] += f * lv.w[k];
                        }
                    }
                    Err(e) => {
                        out[l] = Some(Err(e));
                        lanes[l] = None;
                        zero_lane(&mut [&mut u, &mut vel, &mut acc, &mut rhs], l);
                    }
                }
            }
            self.keff.solve_lanes(&mut rhs);
            self.lanes_update_any(&rhs, &mut u, &mut vel, &mut acc);
            for l in 0..L {
                let Some(lane) = lanes[l].as_mut() else {
                    continue;
                };
                if j > lane.n_steps {
                    continue;
                }
                let (f, run) = (force[l], lane.run);
                let awn = (run.static_load_n - f) / run.unsprung_mass_kg;
                lane.zw = zp[l] + 0.25 * dt * dt * awn;
                lane.vw += 0.5 * dt * (lane.aw + awn);
                lane.aw = awn;
                lane.fine_f[j] = f;
                for (si, s) in lane.sensors.iter().enumerate() {
                    lane.fine_acc[si][j] = (0..4).map(|k| s.2[k] * acc[s.1[k]][l]).sum();
                }
                if !f.is_finite() || !lane.zw.is_finite() {
                    out[l] = Some(Err(TwinError::Numerical(format!(
                        "non-finite state at t = {:.6} s",
                        lane.t_start + j as f64 * dt
                    ))));
                    lanes[l] = None;
                    zero_lane(&mut [&mut u, &mut vel, &mut acc], l);
                } else if j == lane.n_steps {
                    // Done: its lane idles at rest (no denormals from a free decay).
                    zero_lane(&mut [&mut u, &mut vel, &mut acc], l);
                }
            }
        }
        for l in 0..L {
            if let Some(lane) = lanes[l].take() {
                out[l] = Some(Ok(self.lane_finish(lane)));
            }
        }
        out
    }

    /// The Newmark step's effective load without the contact, `rhs = M (a0 u + a2 v + a) +
    /// C (a1 u + v)`, on the lanes of `state = [u, v, a]` (`tmp`, `cv`: scratch).
    #[inline(always)]
    fn lanes_rhs<const L: usize>(
        &self,
        state: [&[[f64; L]]; 3],
        tmp: &mut [[f64; L]],
        cv: &mut [[f64; L]],
        rhs: &mut [[f64; L]],
    ) {
        let [u, vel, acc] = state;
        let dt = self.dt_s;
        let (a0, a1, a2) = (4.0 / (dt * dt), 2.0 / dt, 4.0 / dt);
        for i in 0..u.len() {
            for l in 0..L {
                tmp[i][l] = a0 * u[i][l] + a2 * vel[i][l] + acc[i][l];
                cv[i][l] = a1 * u[i][l] + vel[i][l];
            }
        }
        self.fe.m.matvec_env_lanes(&self.m_env, tmp, rhs);
        for (i, row) in &self.c_rows {
            let mut c_acc = [0.0; L];
            for &(j, cij) in row {
                for l in 0..L {
                    c_acc[l] += cij * cv[j][l];
                }
            }
            for l in 0..L {
                rhs[*i][l] += c_acc[l];
            }
        }
    }

    /// The Newmark update of the lanes' velocities and accelerations from their new
    /// displacements `un`.
    #[inline(always)]
    fn lanes_update<const L: usize>(
        &self,
        un: &[[f64; L]],
        u: &mut [[f64; L]],
        vel: &mut [[f64; L]],
        acc: &mut [[f64; L]],
    ) {
        let dt = self.dt_s;
        let (a0, a2) = (4.0 / (dt * dt), 4.0 / dt);
        for i in 0..u.len() {
            for l in 0..L {
                let un = un[i][l];
                let an = a0 * (un - u[i][l]) - a2 * vel[i][l] - acc[i][l];
                vel[i][l] += 0.5 * dt * (acc[i][l] + an);
                acc[i][l] = an;
                u[i][l] = un;
            }
        }
    }

    /// [`TwinModel::lanes_rhs`], compiled for AVX2 when the CPU has it (the same operations
    /// in wider registers, so the same bits; `ARCHITECTURE.md`, "Wider lanes, same numbers").
    fn lanes_rhs_any<const L: usize>(
        &self,
        state: [&[[f64; L]]; 3],
        tmp: &mut [[f64; L]],
        cv: &mut [[f64; L]],
        rhs: &mut [[f64; L]],
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            #[allow(unsafe_code)]
            unsafe {
                self.lanes_rhs_avx2(state, tmp, cv, rhs);
            }
            return;
        }
        self.lanes_rhs(state, tmp, cv, rhs);
    }

    /// [`TwinModel::lanes_update`], compiled for AVX2 when the CPU has it (the same bits).
    fn lanes_update_any<const L: usize>(
        &self,
        un: &[[f64; L]],
        u: &mut [[f64; L]],
        vel: &mut [[f64; L]],
        acc: &mut [[f64; L]],
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            #[allow(unsafe_code)]
            unsafe {
                self.lanes_update_avx2(un, u, vel, acc);
            }
            return;
        }
        self.lanes_update(un, u, vel, acc);
    }

    /// [`TwinModel::lanes_rhs`] compiled for AVX2 (no FMA: the same bits).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn lanes_rhs_avx2<const L: usize>(
        &self,
        state: [&[[f64; L]]; 3],
        tmp: &mut [[f64; L]],
        cv: &mut [[f64; L]],
        rhs: &mut [[f64; L]],
    ) {
        self.lanes_rhs(state, tmp, cv, rhs);
    }

    /// [`TwinModel::lanes_update`] compiled for AVX2 (no FMA: the same bits).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn lanes_update_avx2<const L: usize>(
        &self,
        un: &[[f64; L]],
        u: &mut [[f64; L]],
        vel: &mut [[f64; L]],
        acc: &mut [[f64; L]],
    ) {
        self.lanes_update(un, u, vel, acc);
    }

    /// A wheel's run set up: its lane and the track's static displacement under its load.
    fn lane_start<'a>(&'a self, run: &'a WheelRun) -> Result<(Lane<'a>, Vec<f64>), TwinError> {
        self.check_run(run)?;
        let flat = match &run.flat {
            Some(f) => Some((FlatProfile::new(f, run.wheel_radius_m)?, *f)),
            None => None,
        };
        let rough = match &run.roughness {
            Some(r) => Some(Roughness::new(r)?),
            None => None,
        };
        let fs = self.layout.fs_hz;
        let period = 1.0 / fs;
        let v = run.speed_mps;
        let zone = self.zone_m;
        // Times relative to the grid origin, s.
        let t_origin = (run.t_at_origin_ns - run.grid_t0_ns) as f64 * 1e-9;
        let t_entry = if run.direction > 0 {
            t_origin
        } else {
            t_origin - zone / v
        };
        let (s_a, s_b) = self.run_s_m;
        let k0 = ((t_entry + s_a / v) / period).ceil() as i64;
        let k1 = ((t_entry + s_b / v) / period).floor() as i64;
        if k1 <= k0 + 1 {
            return Err(TwinError::invalid(
                "speed_mps",
                v,
                "run shorter than two samples",
            ));
        }
        let n_out = (k1 - k0 + 1) as usize;
        let n_steps = (n_out - 1) * self.steps_per_sample;
        let t_start = k0 as f64 * period;
        let sensors: Vec<&(SensorSpec, [usize; 4], [f64; 4])> = self
            .sensors
            .iter()
            .filter(|s| s.0.side == run.side)
            .collect();
        let mut lane = Lane {
            run,
            flat,
            rough,
            zone,
            t_entry,
            t_start,
            dt: self.dt_s,
            k0,
            n_out,
            n_steps,
            fine_acc: vec![vec![0.0; n_steps + 1]; sensors.len()],
            fine_f: vec![0.0; n_steps + 1],
            sensors,
            zw: 0.0,
            vw: 0.0,
            aw: 0.0,
            delta_prev: 0.0,
            lost: false,
        };
        let w_load = run.static_load_n;
        let n = self.fe.n_dof;
        let mut y = vec![0.0; n]; // static influence line at the start
                                  // Static equilibrium at the start.
        let x0 = lane.x_of_s(lane.s_at(0));
        let lv0 = self
            .load_vec(x0)
            .ok_or_else(|| TwinError::Numerical(format!("start position {x0} m off the rail")))?;
        for k in 0..lv0.n {
            y[lv0.dofs[k]] = lv0.w[k];
        }
        self.kstat.solve_in_place(&mut y);
        let u: Vec<f64> = y.iter().map(|yi| w_load * yi).collect();
        let delta_s = (w_load / run.hertz_constant_n_per_m1p5).powf(2.0 / 3.0);
        lane.zw = delta_s + lane.drop_at(lane.s_at(0)) - lane.rough_at(x0)
            + lv0.dot(&u)
            + lv0.flex * w_load;
        lane.delta_prev = delta_s;
        lane.fine_f[0] = w_load;
        Ok((lane, u))
    }

    /// Step `j`'s contact of the wheel in lane `l`, from the effective load `rhs` without it:
    /// (predicted wheel displacement, contact force, load vector).
    fn lane_contact<const L: usize>(
        &self,
        lane: &mut Lane,
        j: usize,
        rhs: &[[f64; L]],
        l: usize,
    ) -> Result<(f64, f64, LoadVec), TwinError> {
        let dt = self.dt_s;
        let run = lane.run;
        let (w_load, ch) = (run.static_load_n, run.hertz_constant_n_per_m1p5);
        let bdt2m = dt * dt / (4.0 * run.unsprung_mass_kg);
        let s = lane.s_at(j);
        let x = lane.x_of_s(s);
        let lv = self
            .load_vec(x)
            .ok_or_else(|| TwinError::Numerical(format!("wheel at {x} m left the rail model")))?;
        // Contact-point predictor displacement and compliance from the inverse columns.
        let mut w_pred = 0.0;
        let mut g = lv.flex;
        for k in 0..lv.n {
            let (col, lo) = self.kinv_col(lv.dofs[k])?;
            let dot: f64 = col
                .iter()
                .zip(&rhs[lo..lo + col.len()])
                .map(|(c, r)| c * r[l])
                .sum();
            w_pred += lv.w[k] * dot;
            for m in 0..lv.n {
                let dm = lv.dofs[m];
                if dm >= lo && dm < lo + col.len() {
                    g += lv.w[k] * lv.w[m] * col[dm - lo];
                }
            }
        }
        let zp = lane.zw + dt * lane.vw + 0.25 * dt * dt * lane.aw;
        let d0 = zp + bdt2m * w_load - lane.drop_at(s) + lane.rough_at(x) - w_pred;
        let c = bdt2m + g;
        let f = if d0 <= 0.0 {
            0.0
        } else {
            let delta = hertz_newton(d0, c * ch, lane.delta_prev.min(d0));
            lane.delta_prev = delta.max(1e-12);
            ch * delta.powf(1.5)
        };
        if f == 0.0 {
            lane.lost = true;
        }
        Ok((zp, f, lv))
    }

    /// A finished lane's signals decimated to the site rate, and its truth.
    fn lane_finish(&self, lane: Lane) -> WheelResult {
        let run = lane.run;
        let fs = self.layout.fs_hz;
        let (n_out, n_steps, r_steps) = (lane.n_out, lane.n_steps, self.steps_per_sample);
        let (v, dt, zone) = (run.speed_mps, self.dt_s, self.zone_m);
        let (t_start, t_entry) = (lane.t_start, lane.t_entry);
        let (s_a, s_b) = self.run_s_m;
        let radius = run.wheel_radius_m;
        let angle0 = run.flat.as_ref().map(|f| f.angle_rad).unwrap_or(0.0);
        let w_load = run.static_load_n;
        let fine_f = &lane.fine_f;
        // Decimate.
        let half = self.aa_taps.len() / 2;
        let accel_mps2: Vec<Vec<f32>> = lane
            .fine_acc
            .iter()
            .map(|fine| {
                (0..n_out)
                    .map(|k| {
                        let c = k * r_steps;
                        let mut acc = 0.0;
                        for (m, h) in self.aa_taps.iter().enumerate() {
                            let idx = (c + m).saturating_sub(half).min(n_steps);
                            acc += h * fine[idx];
                        }
                        acc as f32
                    })
                    .collect()
            })
            .collect();
        let contact_force_n: Vec<f64> = (0..n_out).map(|k| fine_f[k * r_steps]).collect();

        // Truth.
        let t_abs_ns = |j: usize| run.grid_t0_ns + ((t_start + j as f64 * dt) * 1e9).round() as i64;
        let mut zone_max = 0.0f64;
        let mut zone_sum = 0.0;
        let mut zone_n = 0usize;
        for (j, &f) in fine_f.iter().enumerate() {
            let x = lane.x_of_s(lane.s_at(j));
            if (0.0..=zone).contains(&x) {
                zone_max = zone_max.max(f);
                zone_sum += f;
                zone_n += 1;
            }
        }
        let mut impacts = Vec::new();
        let mut zone_impact_max: Option<f64> = None;
        if let Some((_, spec)) = &lane.flat {
            let circ = 2.0 * std::f64::consts::PI * radius;
            let s_first = radius * angle0.rem_euclid(2.0 * std::f64::consts::PI);
            let mut kk = ((s_a - s_first) / circ).floor() as i64;
            loop {
                let sk = s_first + kk as f64 * circ;
                kk += 1;
                if sk > s_b {
                    break;
                }
                let lo = sk - spec.length_m / 2.0;
                let hi = sk + spec.length_m / 2.0 + (0.005 * v).max(spec.length_m);
                let j_of = |s: f64| -> f64 { ((s / v + t_entry - t_start) / dt).round() };
                let ja = j_of(lo).max(0.0) as usize;
                let jb = (j_of(hi).max(0.0) as usize).min(n_steps);
                if ja >= jb {
                    continue;
                }
                let (jm, fm) = (ja..=jb)
                    .map(|j| (j, fine_f[j]))
                    .fold((ja, f64::MIN), |a, b| if b.1 > a.1 { b } else { a });
                let pos = lane.x_of_s(lane.s_at(jm));
                impacts.push(ImpactTruth {
                    t_ns: t_abs_ns(jm),
                    position_m: pos,
                    peak_contact_force_n: fm,
                });
                if (0.0..=zone).contains(&pos) {
                    zone_impact_max = Some(zone_impact_max.map_or(fm, |z: f64| z.max(fm)));
                }
            }
        }
        let peak = zone_impact_max.unwrap_or(zone_max);
        WheelResult {
            t0_ns: run.grid_t0_ns + (lane.k0 as f64 * 1e9 / fs).round() as i64,
            first_sample: lane.k0,
            fs_hz: fs,
            contact_force_n,
            accel_mps2,
            sensor_channels: lane.sensors.iter().map(|s| s.0.channel).collect(),
            impacts,
            peak_contact_force_n: peak,
            load_ratio: peak / w_load,
            static_load_n: w_load,
            mean_contact_force_n: if zone_n > 0 {
                zone_sum / zone_n as f64
            } else {
                f64::NAN
            },
            loss_of_contact: lane.lost,
            speed_mps: v,
            direction: run.direction,
            t_at_origin_ns: run.t_at_origin_ns,
        }
    }
}

/// Wheels simulated side by side by [`TwinModel::run_wheels`].
pub const LANES: usize = 4;

/// One wheel's run inside `TwinModel::run_lanes`: its constants, the wheel's state and its
/// fine-step output.
struct Lane<'a> {
    run: &'a WheelRun,
    flat: Option<(FlatProfile, FlatSpec)>,
    rough: Option<Roughness>,
    /// Zone length, m.
    zone: f64,
    /// Time the wheel enters the zone, s from the grid origin.
    t_entry: f64,
    /// Time of step 0, s from the grid origin.
    t_start: f64,
    /// Time step, s.
    dt: f64,
    /// Grid index of the first output sample.
    k0: i64,
    n_out: usize,
    n_steps: usize,
    sensors: Vec<&'a (SensorSpec, [usize; 4], [f64; 4])>,
    fine_acc: Vec<Vec<f64>>,
    fine_f: Vec<f64>,
    /// Wheel displacement, velocity, acceleration.
    zw: f64,
    vw: f64,
    aw: f64,
    /// Last Hertz compression, the Newton start.
    delta_prev: f64,
    lost: bool,
}

impl Lane<'_> {
    /// Distance from zone entry at step `j`, m.
    fn s_at(&self, j: usize) -> f64 {
        (self.t_start + j as f64 * self.dt - self.t_entry) * self.run.speed_mps
    }
    /// Site coordinate of distance `s` from zone entry, m.
    fn x_of_s(&self, s: f64) -> f64 {
        if self.run.direction > 0 {
            s
        } else {
            self.zone - s
        }
    }
    /// The flat's drop of the wheel centre at distance `s`, m.
    fn drop_at(&self, s: f64) -> f64 {
        let angle0 = self.run.flat.as_ref().map(|f| f.angle_rad).unwrap_or(0.0);
        match &self.flat {
            Some((p, _)) => p.drop_at(angle0 - s / self.run.wheel_radius_m),
            None => 0.0,
        }
    }
    /// Roughness at site coordinate `x`, m.
    fn rough_at(&self, x: f64) -> f64 {
        self.rough.as_ref().map(|r| r.at(x)).unwrap_or(0.0)
    }
}

/// Zeroes lane `l` of every vector.
fn zero_lane<const L: usize>(vs: &mut [&mut Vec<[f64; L]>], l: usize) {
    for v in vs.iter_mut() {
        for e in v.iter_mut() {
            e[l] = 0.0;
        }
    }
}

/// Solves `delta + k delta^1.5 = d0` for delta in [0, d0] (convex, increasing: Newton from the
/// right converges monotonically; a start on the left is moved to d0).
fn hertz_newton(d0: f64, k: f64, start: f64) -> f64 {
    let g = |d: f64| d + k * d.powf(1.5) - d0;
    let mut d = if start > 0.0 && g(start) >= 0.0 {
        start
    } else {
        d0
    };
    for _ in 0..60 {
        let gd = g(d);
        let dg = 1.0 + 1.5 * k * d.sqrt();
        let step = gd / dg;
        d -= step;
        if d <= 0.0 {
            d = 0.0;
            break;
        }
        if step.abs() <= 1e-14 * d0 {
            break;
        }
    }
    d
}

/// Blackman-windowed sinc low-pass for decimation by `r`: cutoff 0.45 of the output rate.
fn design_lowpass(r: usize) -> Vec<f64> {
    let half = 28 * r;
    let n = 2 * half + 1;
    let fc = 0.45 / r as f64; // cycles per fine sample
    let mut h: Vec<f64> = (0..n)
        .map(|i| {
            let m = i as f64 - half as f64;
            let sinc = if m == 0.0 {
                2.0 * fc
            } else {
                (2.0 * std::f64::consts::PI * fc * m).sin() / (std::f64::consts::PI * m)
            };
            let w = 0.42 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / (n - 1) as f64).cos()
                + 0.08 * (4.0 * std::f64::consts::PI * i as f64 / (n - 1) as f64).cos();
            sinc * w
        })
        .collect();
    let s: f64 = h.iter().sum();
    h.iter_mut().for_each(|x| *x /= s);
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Wheels side by side give each wheel's own run bit for bit, whatever shares its batch:
    /// flats of two shapes, roughness, both rails and directions, different speeds (lanes that
    /// end early), a run that fails its check (its lane's error is `run_wheel`'s, the others
    /// unaffected) and a second, partial batch.
    #[test]
    fn wheels_side_by_side_equal_each_wheel_alone() {
        let site = Site::from_file(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/site-example.toml"
        ))
        .expect("example site");
        let opts = TwinOptions {
            dt_s: 1.0 / (2.0 * 25_600.0),
            element_length_m: 0.039,
            bays_before_after: 2,
            margin_bays: 4,
            moving_load: MovingLoad::Spread {
                half_length_m: 0.01,
            },
            ..Default::default()
        };
        let model = TwinModel::new(&site, &opts).expect("model");
        let flat = |shape, angle_rad| FlatSpec {
            shape,
            length_m: 0.05,
            depth_m: None,
            angle_rad,
        };
        let rough = |seed| RoughnessSpec {
            seed,
            min_wavelength_m: 0.00315,
            contact_filter_per_component: true,
            ..RoughnessSpec::default()
        };
        let mut runs = Vec::new();
        let mut r = model.default_run(Side::Left, 25.0);
        r.flat = Some(flat(flatd_types::FlatShape::Rounded, 1.0));
        r.roughness = Some(rough(1));
        runs.push(r);
        let mut r = model.default_run(Side::Right, 22.0);
        r.direction = -1;
        r.roughness = Some(rough(2));
        runs.push(r);
        let mut r = model.default_run(Side::Left, 250.0);
        r.roughness = Some(rough(3));
        runs.push(r);
        let mut r = model.default_run(Side::Right, 31.0);
        r.flat = Some(flat(flatd_types::FlatShape::New, 2.5));
        r.static_load_n *= 1.3;
        runs.push(r);
        let mut r = model.default_run(Side::Left, 28.0);
        r.roughness = Some(rough(5));
        runs.push(r);
        let refs: Vec<&WheelRun> = runs.iter().collect();
        let side_by_side = model.run_wheels(&refs);
        assert_eq!(side_by_side.len(), runs.len());
        for (i, (run, got)) in runs.iter().zip(&side_by_side).enumerate() {
            match (model.run_wheel(run), got) {
                (Ok(a), Ok(b)) => assert!(a == *b, "run {i}: results differ"),
                (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string(), "run {i}"),
                (a, b) => panic!(
                    "run {i}: alone {:?}, side by side {:?}",
                    a.is_ok(),
                    b.is_ok()
                ),
            }
        }
        assert!(
            side_by_side[2].is_err(),
            "250 m/s is outside the allowed speeds"
        );
        // Groups: slowest first, at most LANES, every thread a group.
        let g = TwinModel::lane_groups(&runs, 2);
        assert_eq!(g, vec![vec![1, 0, 4], vec![3, 2]]);
        let g = TwinModel::lane_groups(&runs, 1);
        assert_eq!(g.iter().map(Vec::len).collect::<Vec<_>>(), vec![LANES, 1]);
    }

    #[test]
    fn hertz_newton_solves_the_contact_equation() {
        for &(d0, k) in &[(1e-4, 1e5), (1e-5, 1e3), (3e-4, 1e7)] {
            let d = hertz_newton(d0, k, 0.0);
            // Residual at machine precision relative to d0.
            assert!((d + k * d.powf(1.5) - d0).abs() < 1e-12 * d0);
        }
    }

    #[test]
    fn lowpass_passes_dc_and_stops_above_nyquist() {
        let h = design_lowpass(4);
        let resp = |f: f64| -> f64 {
            // f in cycles per fine sample
            let (mut re, mut im) = (0.0, 0.0);
            for (i, x) in h.iter().enumerate() {
                re += x * (2.0 * std::f64::consts::PI * f * i as f64).cos();
                im += x * (2.0 * std::f64::consts::PI * f * i as f64).sin();
            }
            (re * re + im * im).sqrt()
        };
        assert!((resp(0.0) - 1.0).abs() < 1e-12);
        // Passband up to 0.4 fs: within 0.1 dB (Blackman ripple is far smaller).
        assert!((resp(0.4 / 4.0) - 1.0).abs() < 0.012, "{}", resp(0.1));
        // From the output Nyquist 0.5 fs: below -60 dB.
        for f in [0.5, 0.6, 1.0, 1.5] {
            assert!(resp(f / 4.0) < 1e-3, "{f}: {}", resp(f / 4.0));
        }
    }
}
