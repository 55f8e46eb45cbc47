//! The finite-element track of one rail: Timoshenko rail elements, finite-width pads as an
//! elastic/viscous bed coupling the rail to sleeper masses, ballast spring-dampers to ground.
//! Mesh nodes fall on every pad edge and sleeper centre; DOFs are ordered along the track with
//! each sleeper's DOF placed after its centre node, so the matrices are narrow-banded.

use flatd_types::{PadDamping, PadParams, TrackParams};
use rustfft::num_complex::Complex64;

use crate::band::SymBand;
use crate::element::{Beam, GAUSS4};
use crate::TwinError;

/// How a pad dissipates energy: a static spring (`static_n_per_m`) with, in parallel, a
/// viscous dashpot and any number of Maxwell branches (spring in series with a dashpot). The
/// static spring and the dashpot are spread over the pad width (a bed). Each Maxwell branch is
/// realised in the FE track by one massless internal DOF per pad, coupled by the branch's
/// spring to the rail at the sleeper centre and by its dashpot to the sleeper: lumped at the
/// centre so that it carries no static load at all (a rigid plate under a distributed branch
/// spring would resist the rail's rotation over the pad statically) and adds no band width
/// beyond its own DOF. The pad is 0.16 m wide against a 1.2 m pinned-pinned wavelength.
#[derive(Debug, Clone, PartialEq)]
pub struct PadLaw {
    /// Static stiffness of the whole pad, N/m.
    pub static_n_per_m: f64,
    /// Viscous damping of the whole pad in parallel, N s/m.
    pub viscous_ns_per_m: f64,
    /// Maxwell branches of the whole pad.
    pub branches: Vec<MaxwellBranch>,
}

/// One spring-dashpot (Maxwell) branch of a pad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaxwellBranch {
    /// Spring, N/m (whole pad).
    pub stiffness_n_per_m: f64,
    /// Dashpot, N s/m (whole pad); relaxation time = dashpot / spring.
    pub damping_ns_per_m: f64,
}

impl PadLaw {
    /// The law of a track file's pad. A constant-loss pad gets branches at relaxation
    /// frequencies `f_j` log-uniform over its band, of equal strength `g k0`, where `g` makes the
    /// loss factor exactly `eta` at the band centre `f_c`: with `x_j = f_c / f_j`,
    /// `S1 = sum x_j / (1 + x_j^2)` and `S2 = sum x_j^2 / (1 + x_j^2)`, `g = eta / (S1 - eta S2)`,
    /// and `k0 = k_s / (1 + g S2)` keeps the storage stiffness at `f_c` at the file's value.
    pub fn from_pad(pad: &PadParams) -> Result<Self, TwinError> {
        match pad.damping {
            PadDamping::Viscous { damping_ns_per_m } => Ok(Self {
                static_n_per_m: pad.stiffness_n_per_m,
                viscous_ns_per_m: damping_ns_per_m,
                branches: Vec::new(),
            }),
            PadDamping::ConstantLoss {
                loss_factor,
                f_min_hz,
                f_max_hz,
                branches,
            } => {
                if !(loss_factor.is_finite() && loss_factor > 0.0 && loss_factor < 1.0) {
                    return Err(TwinError::invalid(
                        "pad.damping.loss_factor",
                        loss_factor,
                        "allowed above 0 to below 1",
                    ));
                }
                if !(f_min_hz.is_finite() && f_min_hz > 0.0 && f_max_hz >= f_min_hz) {
                    return Err(TwinError::invalid(
                        "pad.damping.f_min_hz",
                        f_min_hz,
                        "need 0 < f_min_hz <= f_max_hz",
                    ));
                }
                if !(1..=8).contains(&branches) {
                    return Err(TwinError::invalid(
                        "pad.damping.branches",
                        branches as f64,
                        "allowed 1 to 8",
                    ));
                }
                let n = branches as usize;
                let fc = (f_min_hz * f_max_hz).sqrt();
                let fj: Vec<f64> = (0..n)
                    .map(|j| {
                        if n == 1 {
                            fc
                        } else {
                            f_min_hz * (f_max_hz / f_min_hz).powf(j as f64 / (n - 1) as f64)
                        }
                    })
                    .collect();
                let (mut s1, mut s2) = (0.0, 0.0);
                for f in &fj {
                    let x = fc / f;
                    s1 += x / (1.0 + x * x);
                    s2 += x * x / (1.0 + x * x);
                }
                let den = s1 - loss_factor * s2;
                if den <= 1e-9 {
                    return Err(TwinError::invalid(
                        "pad.damping.loss_factor",
                        loss_factor,
                        &format!(
                            "too large for {n} branches over {f_min_hz}-{f_max_hz} Hz \
                             (below {:.3} reachable)",
                            s1 / s2
                        ),
                    ));
                }
                let g = loss_factor / den;
                let k0 = pad.stiffness_n_per_m / (1.0 + g * s2);
                Ok(Self {
                    static_n_per_m: k0,
                    viscous_ns_per_m: 0.0,
                    branches: fj
                        .iter()
                        .map(|f| MaxwellBranch {
                            stiffness_n_per_m: g * k0,
                            damping_ns_per_m: g * k0 / (2.0 * std::f64::consts::PI * f),
                        })
                        .collect(),
                })
            }
        }
    }

    /// Complex dynamic stiffness of the whole pad (rail and sleeper as rigid blocks), N/m:
    /// `k0 + i w c + sum k_j i w c_j / (k_j + i w c_j)`.
    pub fn complex_stiffness(&self, f_hz: f64) -> Complex64 {
        let w = 2.0 * std::f64::consts::PI * f_hz;
        let mut k = Complex64::new(self.static_n_per_m, w * self.viscous_ns_per_m);
        for b in &self.branches {
            let iwc = Complex64::new(0.0, w * b.damping_ns_per_m);
            k += b.stiffness_n_per_m * iwc / (b.stiffness_n_per_m + iwc);
        }
        k
    }

    /// Loss factor `Im k / Re k` at `f_hz`.
    pub fn loss_factor(&self, f_hz: f64) -> f64 {
        let k = self.complex_stiffness(f_hz);
        k.im / k.re
    }
}

/// One rail element.
#[derive(Debug, Clone, Copy)]
pub struct Elem {
    /// Global DOFs (w1, theta1, w2, theta2).
    pub dofs: [usize; 4],
    /// Left node position, m.
    pub x0_m: f64,
    /// Length, m.
    pub l_m: f64,
    /// The sleeper whose pad lies under this element, if any.
    pub pad_sleeper: Option<usize>,
}

/// Assembled FE track of one rail.
#[derive(Debug, Clone)]
pub struct TrackFe {
    /// Rail section.
    pub beam: Beam,
    /// Node positions, m, increasing.
    pub nodes_x_m: Vec<f64>,
    /// Elements, in order of position.
    pub elems: Vec<Elem>,
    /// Sleeper centre positions, m.
    pub sleepers_x_m: Vec<f64>,
    /// Sleeper DOF indices.
    pub sleeper_dofs: Vec<usize>,
    /// Massless internal DOFs of the pads' Maxwell branches: sleeper `s`, branch `j` at
    /// `branch_dofs[s * n_branches + j]` (empty for a viscous pad).
    pub branch_dofs: Vec<usize>,
    /// The pad law the track was assembled with.
    pub pad_law: PadLaw,
    /// Number of DOFs.
    pub n_dof: usize,
    /// Stiffness.
    pub k: SymBand<f64>,
    /// Mass.
    pub m: SymBand<f64>,
    /// Damping.
    pub c: SymBand<f64>,
}

/// A point on the rail: element index and local coordinate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RailPoint {
    /// Element.
    pub elem: usize,
    /// Local coordinate in [0, 1].
    pub xi: f64,
}

/// Checks the physical parameters of a track, naming the first bad one.
pub fn check_track(t: &TrackParams) -> Result<(), TwinError> {
    let pos = |name: &str, v: f64| -> Result<(), TwinError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(TwinError::invalid(
                name,
                v,
                "must be a positive finite number",
            ))
        }
    };
    let nonneg = |name: &str, v: f64| -> Result<(), TwinError> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(TwinError::invalid(name, v, "must be zero or positive"))
        }
    };
    pos("rail.youngs_modulus_pa", t.rail.youngs_modulus_pa)?;
    pos("rail.shear_modulus_pa", t.rail.shear_modulus_pa)?;
    pos("rail.density_kg_m3", t.rail.density_kg_m3)?;
    pos("rail.area_m2", t.rail.area_m2)?;
    pos("rail.second_moment_m4", t.rail.second_moment_m4)?;
    pos("rail.shear_coefficient", t.rail.shear_coefficient)?;
    pos("pad.stiffness_n_per_m", t.pad.stiffness_n_per_m)?;
    pos("pad.width_m", t.pad.width_m)?;
    match &t.pad.damping {
        PadDamping::Viscous { damping_ns_per_m } => {
            nonneg("pad.damping.damping_ns_per_m", *damping_ns_per_m)?
        }
        PadDamping::ConstantLoss { .. } => {
            PadLaw::from_pad(&t.pad)?;
        }
    }
    for (i, s) in t.supports.iter().enumerate() {
        if !(s.ballast_factor.is_finite() && (0.0..=10.0).contains(&s.ballast_factor)) {
            return Err(TwinError::invalid(
                &format!("supports[{i}].ballast_factor"),
                s.ballast_factor,
                "allowed 0 to 10",
            ));
        }
    }
    pos("sleeper.mass_kg", t.sleeper.mass_kg)?;
    pos("sleeper.spacing_m", t.sleeper.spacing_m)?;
    pos("ballast.stiffness_n_per_m", t.ballast.stiffness_n_per_m)?;
    nonneg("ballast.damping_ns_per_m", t.ballast.damping_ns_per_m)?;
    if t.sleeper.spacing_m <= t.pad.width_m {
        return Err(TwinError::invalid(
            "sleeper.spacing_m",
            t.sleeper.spacing_m,
            &format!("must exceed the pad width {} m", t.pad.width_m),
        ));
    }
    Ok(())
}

/// The rail section of a track file.
pub fn beam_of(t: &TrackParams) -> Beam {
    let r = &t.rail;
    Beam {
        ei_nm2: r.youngs_modulus_pa * r.second_moment_m4,
        kga_n: r.shear_coefficient * r.shear_modulus_pa * r.area_m2,
        rho_a_kg_per_m: r.density_kg_m3 * r.area_m2,
        rho_i_kg_m: r.density_kg_m3 * r.second_moment_m4,
    }
}

impl TrackFe {
    /// Builds and assembles the track over the given sleeper positions (increasing, m). The rail
    /// runs from the first pad's outer edge to the last pad's outer edge, with free ends. Every
    /// sleeper has the nominal ballast (`t.supports` is applied by [`crate::TwinModel`], which
    /// knows where the zone is; see [`TrackFe::build_supported`]).
    pub fn build(
        t: &TrackParams,
        sleepers_x_m: &[f64],
        element_length_m: f64,
    ) -> Result<Self, TwinError> {
        Self::build_supported(t, sleepers_x_m, element_length_m, &[])
    }

    /// As [`TrackFe::build`], with the ballast stiffness and damping under sleeper `i` times
    /// `ballast_factors[i]` (missing entries: 1).
    pub fn build_supported(
        t: &TrackParams,
        sleepers_x_m: &[f64],
        element_length_m: f64,
        ballast_factors: &[f64],
    ) -> Result<Self, TwinError> {
        check_track(t)?;
        for (i, &f) in ballast_factors.iter().enumerate() {
            if !(f.is_finite() && (0.0..=10.0).contains(&f)) {
                return Err(TwinError::invalid(
                    &format!("ballast factor of sleeper {i}"),
                    f,
                    "allowed 0 to 10",
                ));
            }
        }
        let law = PadLaw::from_pad(&t.pad)?;
        let nbr = law.branches.len();
        if !(element_length_m.is_finite() && element_length_m > 1e-3 && element_length_m <= 0.2) {
            return Err(TwinError::invalid(
                "element_length_m",
                element_length_m,
                "allowed 0.001 to 0.2 m",
            ));
        }
        let wp = t.pad.width_m;
        for (i, w) in sleepers_x_m.windows(2).enumerate() {
            let gap = w[1] - w[0];
            if gap.is_nan() || gap <= wp {
                return Err(TwinError::invalid(
                    &format!("bay {i} spacing (sleepers at {} and {} m)", w[0], w[1]),
                    w[1] - w[0],
                    &format!("spacing must exceed the pad width {wp} m"),
                ));
            }
        }
        if sleepers_x_m.len() < 2 {
            return Err(TwinError::invalid(
                "sleepers",
                sleepers_x_m.len() as f64,
                "at least 2 sleepers",
            ));
        }
        let beam = beam_of(t);
        let n_half = ((wp / 2.0) / element_length_m).ceil().max(1.0) as usize;
        // Nodes and element pad flags.
        let mut nodes_x = Vec::new();
        let mut node_is_centre: Vec<Option<usize>> = Vec::new();
        let mut elem_pad: Vec<Option<usize>> = Vec::new();
        let ns = sleepers_x_m.len();
        for (si, &xs) in sleepers_x_m.iter().enumerate() {
            let a = xs - wp / 2.0;
            for k in 0..2 * n_half {
                let x = a + wp * k as f64 / (2 * n_half) as f64;
                nodes_x.push(if k == n_half { xs } else { x });
                node_is_centre.push(if k == n_half { Some(si) } else { None });
                elem_pad.push(Some(si));
            }
            let b = xs + wp / 2.0;
            if si + 1 < ns {
                let c = sleepers_x_m[si + 1] - wp / 2.0;
                let nf = ((c - b) / element_length_m).ceil().max(1.0) as usize;
                for k in 0..nf {
                    nodes_x.push(b + (c - b) * k as f64 / nf as f64);
                    node_is_centre.push(None);
                    elem_pad.push(None);
                }
            } else {
                nodes_x.push(b);
                node_is_centre.push(None);
            }
        }
        // DOF numbering.
        let mut node_dof = Vec::with_capacity(nodes_x.len());
        let mut sleeper_dofs = vec![0usize; ns];
        let mut branch_dofs = Vec::with_capacity(ns * nbr);
        let mut centre_w = vec![0usize; ns];
        let mut next = 0usize;
        for c in &node_is_centre {
            node_dof.push(next);
            next += 2;
            if let Some(si) = c {
                centre_w[*si] = next - 2;
                sleeper_dofs[*si] = next;
                for j in 0..nbr {
                    branch_dofs.push(next + 1 + j);
                }
                next += 1 + nbr;
            }
        }
        let n_dof = next;
        let elems: Vec<Elem> = (0..nodes_x.len() - 1)
            .map(|e| Elem {
                dofs: [
                    node_dof[e],
                    node_dof[e] + 1,
                    node_dof[e + 1],
                    node_dof[e + 1] + 1,
                ],
                x0_m: nodes_x[e],
                l_m: nodes_x[e + 1] - nodes_x[e],
                pad_sleeper: elem_pad[e],
            })
            .collect();
        let mut bw = 0usize;
        for e in &elems {
            let mut lo = e.dofs[0];
            let mut hi = e.dofs[3];
            if let Some(s) = e.pad_sleeper {
                lo = lo.min(sleeper_dofs[s]);
                hi = hi.max(sleeper_dofs[s] + nbr);
            }
            bw = bw.max(hi - lo);
        }
        let mut k = SymBand::zeros(n_dof, bw);
        let mut m = SymBand::zeros(n_dof, bw);
        let mut c = SymBand::zeros(n_dof, bw);
        let kbed = law.static_n_per_m / wp;
        let cbed = law.viscous_ns_per_m / wp;
        for e in &elems {
            let ke = beam.stiffness(e.l_m);
            let me = beam.mass(e.l_m);
            for i in 0..4 {
                for j in 0..=i {
                    k.add(e.dofs[i], e.dofs[j], ke[i][j]);
                    m.add(e.dofs[i], e.dofs[j], me[i][j]);
                }
            }
            if let Some(s) = e.pad_sleeper {
                // Bed integrals: Nn = int N^T N dx, Ns = int N dx over the element.
                let mut nn = [[0.0; 4]; 4];
                let mut nsum = [0.0; 4];
                for (p, w) in GAUSS4.0.iter().zip(GAUSS4.1.iter()) {
                    let n = beam.shape(e.l_m, *p);
                    for i in 0..4 {
                        nsum[i] += w * e.l_m * n[i];
                        for j in 0..4 {
                            nn[i][j] += w * e.l_m * n[i] * n[j];
                        }
                    }
                }
                let sd = sleeper_dofs[s];
                for i in 0..4 {
                    for j in 0..=i {
                        k.add(e.dofs[i], e.dofs[j], kbed * nn[i][j]);
                        c.add(e.dofs[i], e.dofs[j], cbed * nn[i][j]);
                    }
                    k.add(e.dofs[i], sd, -kbed * nsum[i]);
                    c.add(e.dofs[i], sd, -cbed * nsum[i]);
                }
                k.add(sd, sd, kbed * e.l_m);
                c.add(sd, sd, cbed * e.l_m);
            }
        }
        for (si, &sd) in sleeper_dofs.iter().enumerate() {
            let f = ballast_factors.get(si).copied().unwrap_or(1.0);
            m.add(sd, sd, t.sleeper.mass_kg);
            k.add(sd, sd, f * t.ballast.stiffness_n_per_m);
            c.add(sd, sd, f * t.ballast.damping_ns_per_m);
            // Maxwell branches: spring from the rail at the sleeper centre to the plate, dashpot
            // from the plate to the sleeper.
            for (j, b) in law.branches.iter().enumerate() {
                let zd = branch_dofs[si * nbr + j];
                let wd = centre_w[si];
                k.add(wd, wd, b.stiffness_n_per_m);
                k.add(zd, zd, b.stiffness_n_per_m);
                k.add(wd, zd, -b.stiffness_n_per_m);
                c.add(zd, zd, b.damping_ns_per_m);
                c.add(sd, sd, b.damping_ns_per_m);
                c.add(zd, sd, -b.damping_ns_per_m);
            }
        }
        Ok(Self {
            beam,
            nodes_x_m: nodes_x,
            elems,
            sleepers_x_m: sleepers_x_m.to_vec(),
            sleeper_dofs,
            branch_dofs,
            pad_law: law,
            n_dof,
            k,
            m,
            c,
        })
    }

    /// Locates `x_m` on the rail, or `None` outside it.
    pub fn locate(&self, x_m: f64) -> Option<RailPoint> {
        let first = *self.nodes_x_m.first()?;
        let last = *self.nodes_x_m.last()?;
        if !(x_m >= first && x_m <= last) {
            return None;
        }
        let i = self.nodes_x_m.partition_point(|&nx| nx <= x_m);
        let e = i.saturating_sub(1).min(self.elems.len() - 1);
        let el = &self.elems[e];
        Some(RailPoint {
            elem: e,
            xi: ((x_m - el.x0_m) / el.l_m).clamp(0.0, 1.0),
        })
    }

    /// Shape-function weights of rail displacement at a point: (DOFs, weights).
    pub fn weights(&self, p: RailPoint) -> ([usize; 4], [f64; 4]) {
        let el = &self.elems[p.elem];
        (el.dofs, self.beam.shape(el.l_m, p.xi))
    }

    /// Local flexibility under a point load at `p` (Blanco 2019 correction), m/N.
    pub fn local_flexibility(&self, p: RailPoint) -> f64 {
        let el = &self.elems[p.elem];
        self.beam.local_flexibility(el.l_m, p.xi)
    }

    /// Rail extent, m.
    pub fn extent_m(&self) -> (f64, f64) {
        (self.nodes_x_m[0], *self.nodes_x_m.last().unwrap_or(&0.0))
    }
}
