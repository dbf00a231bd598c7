//! Reproductions of the paper's experiments, built from the library's own parts.

pub mod linear;
