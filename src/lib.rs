//! facecal: semantic calibration and tracker fine-tuning for facial rigs.
//!
//! Implements "Improving Facial Rig Semantics for Tracking and Retargeting" (Omens, Thurman,
//! Yu, Fedkiw; Computer Graphics Forum 2026). Equation numbers refer to its supplementary
//! material. Layout, bottom up:
//!
//! - [`rig`]: the [`rig::Rig`] trait and its frameworks (linear, blendshape, …);
//! - [`optim`]: the one optimisation loop (SGD, L-BFGS), and the bounded tracker's solvers
//!   (the exact bounded-L1 QP, projected Levenberg-Marquardt);
//! - [`tracker`]: geometry → controls behind the [`tracker::Tracker`] trait;
//! - [`implicit`]: ∂ℓ/∂c → ∂ℓ/∂θ through the tracker (Eq. 8/36b) and Broyden estimates (Eq. 1-4);
//! - [`paper`]: the paper's linear examples (Section 3), end to end.

// Numeric kernels index several arrays in lock-step; ranges read better than zips there.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

pub mod arkit;
pub mod calibrate;
pub mod cli;
pub mod demo;
pub mod error;
pub mod experiment;
pub mod expressions;
pub mod files;
pub mod finetune;
pub mod fit;
pub mod implicit;
pub mod io;
pub mod linalg;
pub mod metrics;
pub mod optim;
pub mod paper;
pub mod report;
pub mod retarget;
pub mod rig;
pub mod synth;
pub mod track;
pub mod tracker;

pub use error::{Error, Result};
