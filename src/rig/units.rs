//! Units: the rig's length scale s, the one number every length-dependent default is scaled by.
//!
//! The pipeline's defaults (tracker L1 weight, temporal smoothing, fine-tuning's learning
//! rate and γ2/γε, synthetic noise) are tuned for a face in centimetres. A rig whose lengths are s times those of the same face in cm (s = 0.01 for
//! metres, 10 for millimetres) has length scale s, and a default that carries a length to the
//! power k is used ×s^k ([`Length`]). So a rig in metres and the same rig in cm give the same
//! controls.
//!
//! s comes from, in this order:
//! 1. the unit set on the rig ([`Inputs::set_length_scale`](super::Inputs::set_length_scale)):
//!    a rig file's recorded unit (`m`, `cm`, `mm`) or the command line's `--units`;
//! 2. else the rig's geometry: the power of ten that brings the largest extent of the rest
//!    points nearest to [`REFERENCE_SIZE_CM`] (a face 4.7-47 units across is in cm, s = 1; one
//!    0.047-0.47 across is in metres, s = 0.01). A power of ten, not the size itself, so that
//!    s is a unit: it does not change with the face's proportions or with θ.
//!
//! Rigs without vertex outputs (joint DOFs, the linear examples) have s = 1 unless set.

use super::{OutputKind, Rig};

/// The face size the inference compares with (cm): a rig whose rest points span about this
/// many units is taken to be in cm.
pub const REFERENCE_SIZE_CM: f64 = 15.0;

/// The units `--units` accepts, for messages.
pub const UNIT_CHOICES: &str = "`m`, `cm` or `mm`";

/// Centimetres per `unit` (`m` 100, `cm` 1, `mm` 0.1), or `None` for another name.
pub fn cm_per_unit(unit: &str) -> Option<f64> {
    match unit {
        "m" => Some(100.0),
        "cm" => Some(1.0),
        "mm" => Some(0.1),
        _ => None,
    }
}

/// The length scale of a rig in `unit` (`m` 0.01, `cm` 1, `mm` 10), or `None` for another name.
pub fn scale_of_unit(unit: &str) -> Option<f64> {
    match unit {
        "m" => Some(0.01),
        "cm" => Some(1.0),
        "mm" => Some(10.0),
        _ => None,
    }
}

/// The length scale of `--units` / a recorded unit; the error names `option` and the choices.
pub fn parse_units(option: &str, unit: &str) -> crate::error::Result<f64> {
    scale_of_unit(unit).ok_or_else(|| {
        crate::error::Error::invalid(format!(
            "{option} {unit}: unknown length unit; expected {UNIT_CHOICES}"
        ))
    })
}

/// s from the rig's geometry (rule 2 of the module docs): 10^round(log10(extent / 15)), the
/// extent the largest of the rest points' x, y and z ranges; 1 for rigs without vertices.
pub fn infer_length_scale<R: Rig + ?Sized>(rig: &R) -> f64 {
    let out = rig.outputs();
    if out.kind != OutputKind::Vertices || out.len == 0 || out.len != 3 * out.points {
        return 1.0;
    }
    let rest = {
        let mut v = vec![0.0; out.len];
        let c = vec![0.0; rig.inputs().n_controls()];
        rig.eval_into(&c, rig.inputs().params(), &mut v);
        v
    };
    let e = crate::linalg::extent3(&rest)
        .into_iter()
        .fold(0.0, f64::max);
    if !(e.is_finite() && e > 0.0) {
        return 1.0;
    }
    let k = (e / REFERENCE_SIZE_CM).log10().round();
    // Exact for the usual units: 10^-2 is the f64 nearest 0.01, as `scale_of_unit` gives.
    match k as i32 {
        0 => 1.0,
        k if k > 0 => 10f64.powi(k),
        k => 1.0 / 10f64.powi(-k),
    }
}

/// Per entry of θ its length unit on a rig of length scale `s`: s on
/// [`Rig::length_params`] (blendshape deltas, PCA expression bases, joint translations), 1
/// elsewhere (all 1 when s = 1). Optimisers over θ run in the unitless θ/u.
pub fn param_units<R: Rig + ?Sized>(rig: &R, s: f64) -> Vec<f64> {
    let mut u = vec![1.0; rig.inputs().n_params()];
    if s != 1.0 {
        for b in rig.length_params().blocks() {
            u[b.clone()].iter_mut().for_each(|x| *x = s);
        }
    }
    u
}

/// How a value carries lengths: a value with `power` k is used as value · s^k on a rig of
/// length scale s (k = 2 for a weight on squared lengths, e.g. the tracker's L1 weight next to
/// a mean squared error; k = 1 for a length; k = −2 for a weight on squared lengths that must
/// stay unitless, e.g. γ2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Length {
    /// The rig's length scale s.
    pub scale: f64,
}

impl Length {
    /// `value` · s^`power` (`value` itself when s = 1, bit for bit).
    pub fn apply(self, value: f64, power: i32) -> f64 {
        if self.scale == 1.0 || power == 0 {
            value
        } else {
            value * self.scale.powi(power)
        }
    }
}
