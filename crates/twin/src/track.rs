//! The finite-element track of one rail: Timoshenko rail elements, finite-width pads as an
//! elastic/viscous bed coupling the rail to sleeper masses, ballast spring-dampers to ground.
//! Mesh nodes fall on every pad edge and sleeper centre; DOFs are ordered along the track with
//! each sleeper's DOF placed after its centre node, so the matrices are narrow-banded.

use flatd_types::{PadDamping, TrackParams};

use crate::band::SymBand;
use crate::element::{Beam, GAUSS4};
use crate::TwinError;

/// How a pad dissipates energy. The seam for frequency-dependent laws: a law stamps its
/// stiffness and damping into the bed of every pad element and may later own internal DOFs
/// (a Zener / Prony-series pad adds one DOF per Maxwell branch between bed and sleeper).
#[derive(Debug, Clone, PartialEq)]
pub enum PadLaw {
    /// Constant viscous damping of the whole pad, spread over its width (the seed's model).
    Viscous {
        /// Pad damping, N s/m (whole pad).
        damping_ns_per_m: f64,
    },
}

impl PadLaw {
    /// The law named in a track file.
    pub fn from_params(d: &PadDamping) -> Self {
        match d {
            PadDamping::Viscous { damping_ns_per_m } => Self::Viscous {
                damping_ns_per_m: *damping_ns_per_m,
            },
        }
    }

    /// Damping per unit pad length, N s/m^2.
    fn bed_damping_per_m(&self, width_m: f64) -> f64 {
        match self {
            Self::Viscous { damping_ns_per_m } => damping_ns_per_m / width_m,
        }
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
    /// runs from the first pad's outer edge to the last pad's outer edge, with free ends.
    pub fn build(
        t: &TrackParams,
        sleepers_x_m: &[f64],
        element_length_m: f64,
    ) -> Result<Self, TwinError> {
        check_track(t)?;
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
        let mut next = 0usize;
        for c in &node_is_centre {
            node_dof.push(next);
            next += 2;
            if let Some(si) = c {
                sleeper_dofs[*si] = next;
                next += 1;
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
                hi = hi.max(sleeper_dofs[s]);
            }
            bw = bw.max(hi - lo);
        }
        let mut k = SymBand::zeros(n_dof, bw);
        let mut m = SymBand::zeros(n_dof, bw);
        let mut c = SymBand::zeros(n_dof, bw);
        let law = PadLaw::from_params(&t.pad.damping);
        let kbed = t.pad.stiffness_n_per_m / wp;
        let cbed = law.bed_damping_per_m(wp);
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
        for &sd in &sleeper_dofs {
            m.add(sd, sd, t.sleeper.mass_kg);
            k.add(sd, sd, t.ballast.stiffness_n_per_m);
            c.add(sd, sd, t.ballast.damping_ns_per_m);
        }
        Ok(Self {
            beam,
            nodes_x_m: nodes_x,
            elems,
            sleepers_x_m: sleepers_x_m.to_vec(),
            sleeper_dofs,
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
