//! The noise-aware solve of Eq. 33 for rigs linear in θ ([`LinearFit`]): the masked data term
//! plus a Gaussian prior on the *correction* Δ = θ − θ0 of every unknown column,
//!
//!   min_Δ Σ_k w_k Σ_(v ∈ M_k) ‖Σ_u a_ku Δ_uv − r_kv‖² + λ Σ_u [ Σ_(v,w) ∈ E ‖Δ_uv − Δ_uw‖²
//!                                                          + Σ_v η_uv ‖Δ_uv‖² ],
//!
//! E the mesh edges (Δ = 0 outside a column's support: a shape does not jump at the edge of
//! its support), η_uv = β / (m_uv + ε)² with m_uv ∈ [0, 1] the template column's displacement
//! at v relative to its largest: where the template's shape does not move the skin, the
//! performer's shape is not expected to either, so a correction there needs strong evidence
//! (the per-vertex weighting of Li, Weise and Pauly's example-based facial rigging, 2010). The
//! same term decides how an expression that moves several controls at once (only their sum is
//! seen) is split between them: in proportion to where each template shape moves.
//!
//! The weight λ is chosen from the data and the capture noise σ_y of the residuals r: the λ
//! that minimises Stein's unbiased estimate of the fit's risk,
//!
//!   SURE(λ) = ‖W^½(r − r̂_λ)‖² − σ_y² tr W + 2 σ_y² tr(W S_λ),   S_λ = ∂r̂_λ/∂r,
//!
//! with tr(W S_λ) estimated by a Hutchinson probe (a Rademacher vector, fixed seed) — an estimate of ‖r̂_λ − E r‖², the error against the noise-free
//! captures, without ground truth. With σ_y = 0 it picks the smallest λ (the interpolating
//! solve). The three coordinates share one matrix: each λ is one preconditioned conjugate
//! gradient solve with four right-hand sides (the data's three coordinates and the probe), block-Jacobi
//! preconditioned per vertex, warm-started from the previous λ.

use crate::rig::LinearFit;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How the prior weight λ is set.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PriorWeight {
    /// Chosen by SURE from the noise estimate and the data (default).
    Auto,
    /// This λ (relative to the mean expression weight).
    Fixed(f64),
}

/// Settings of the prior on the correction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorOptions {
    /// λ (default: auto).
    pub weight: PriorWeight,
    /// β: the magnitude term's weight next to the edge term (default 1e-5: away from where
    /// the template moves, a correction decays over about ε/√β ≈ 16 mesh edges).
    pub magnitude_weight: f64,
    /// ε: the magnitude floor (default 0.05).
    pub magnitude_floor: f64,
    /// Also smooth the (pooled) neutral before it replaces the rig's rest (default false).
    /// Off by default: SURE picks the λ that brings the neutral closest to the noise-free one,
    /// but the smooth bias that λ leaves is read by the tracker as expression, while the white
    /// noise it removes mostly is not (the shapes are smooth). Measured by `facecal experiment
    /// --noise 0.02 --no-finetune --no-select-tracker --smooth-neutral` (seeds 1-5),
    /// calibrated/fitted control MAE with it vs without: demo 0.936 vs 0.934, ICT 0.729 vs
    /// 0.730, joint 0.890 vs 0.890, PCA 0.617 vs 0.637. Turn it on for a clean neutral mesh
    /// (export, retargeting onto the
    /// performer).
    pub neutral: bool,
    /// Weigh down the captures that disagree with the others about the shapes they share
    /// ([`solve_robust`]; default true).
    pub robust: bool,
}

impl Default for PriorOptions {
    fn default() -> Self {
        PriorOptions {
            weight: PriorWeight::Auto,
            magnitude_weight: 1e-5,
            magnitude_floor: 0.05,
            neutral: false,
            robust: true,
        }
    }
}

/// The range of λ searched (largest, smallest), relative to the mean expression weight.
pub const LAMBDA_GRID: (f64, f64) = (1e3, 1e-3);

/// Right-hand sides of every solve: the data's three coordinates and one probe.
const RHS: usize = 4;

/// See [`System::new`]: entries below this relative template displacement without data are
/// not unknowns.
const MIN_MAGNITUDE: f64 = 0.01;

/// Relative residual of the conjugate-gradient solves while λ is searched, and of the final one.
const SEARCH_TOL: f64 = 1e-2;
const FINAL_TOL: f64 = 1e-4;

/// What the solve did.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SmoothReport {
    /// λ used (relative to the mean expression weight).
    pub lambda: f64,
    /// Effective parameters of the fit at λ, tr(S) over all coordinates (Hutchinson
    /// estimate; expression weights divided out).
    pub dof: f64,
    /// Observations (masked point coordinates that an unknown column reaches).
    pub observations: usize,
    /// Unknowns (per-vertex corrections × 3).
    pub unknowns: usize,
    /// σ_y used by SURE.
    pub residual_noise: f64,
    /// Every λ tried.
    pub curve: Vec<CurvePoint>,
    /// Conjugate-gradient iterations over all solves.
    pub iterations: usize,
    /// Per group of columns activated together, when solved per group.
    pub groups: Vec<GroupReport>,
    /// Per expression of the fit, the factor the robust reweighting put on its weight
    /// ([`solve_robust`]; 1 where it did not; empty with a fixed λ, solved as one system).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub expression_weights: Vec<f64>,
}

/// One group of columns of an automatic [`solve`].
#[derive(Clone, Debug, Default, Serialize)]
pub struct GroupReport {
    /// The group's columns (indices into [`LinearFit::columns`]).
    pub columns: Vec<usize>,
    /// Its λ.
    pub lambda: f64,
    /// Its effective parameters.
    pub dof: f64,
    /// Its unknowns.
    pub unknowns: usize,
    /// The residual noise its SURE used.
    pub residual_noise: f64,
    /// The factor on each of its expressions' weights (in the order of the fit's expressions
    /// that activate the group) from the robust reweighting ([`solve_robust`]); empty when
    /// the group has one expression.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub robust_weights: Vec<f64>,
}

/// One λ of the search.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct CurvePoint {
    /// λ.
    pub lambda: f64,
    /// SURE(λ).
    pub sure: f64,
    /// The weighted residual sum of squares.
    pub rss: f64,
    /// Degrees of freedom (Hutchinson).
    pub dof: f64,
}

/// The vertex-major linear system of a [`LinearFit`] with its prior.
struct System<'a> {
    fit: &'a LinearFit,
    /// Per vertex, its entries vstart[v]..vstart[v + 1] (one per unknown column there).
    vstart: Vec<usize>,
    /// Per entry: column and slot.
    col: Vec<u32>,
    slot: Vec<u32>,
    /// Per entry: neighbour entries of the same column, nstart[e]..nstart[e + 1].
    nstart: Vec<usize>,
    nbr: Vec<u32>,
    /// Per entry: mesh degree of its vertex + η (the prior's diagonal, without λ).
    diag: Vec<f64>,
    /// Per vertex, its diagonal blocks vblk[v]..vblk[v + 1] of `blocks`: the data's normal
    /// matrix N_v is block diagonal over the groups of columns that some expression activates
    /// together (the entries of a vertex are ordered by group).
    vblk: Vec<usize>,
    /// (first entry, size, offset in `normal`) of each block.
    blocks: Vec<(usize, usize, usize)>,
    /// The blocks of N_v, row-major.
    normal: Vec<f64>,
    /// Mean expression weight (λ's unit).
    wbar: f64,
    /// ρ of ρ‖Δ‖² (absolute).
    ridge: f64,
    /// Fixed vertex chunks of the parallel passes.
    chunks: Vec<(usize, usize)>,
}

/// slot_of[u][v]: the slot of vertex v in column u (u32::MAX: not in the support). Entries
/// where the template barely moves (m < MIN_MAGNITUDE) and no expression that activates the
/// column sees the vertex have nothing to learn from: their correction stays 0 (the
/// correction decays there anyway, see `magnitude_weight`).
fn column_slots(fit: &LinearFit) -> Vec<Vec<u32>> {
    let nv = fit.n_vertices;
    fit.columns
        .iter()
        .enumerate()
        .map(|(u, c)| {
            let mut seen = vec![false; nv];
            for x in fit.expressions.iter().filter(|x| x.weight != 0.0) {
                if x.activation[u] != 0.0 {
                    seen.iter_mut().zip(&x.mask).for_each(|(s, m)| *s |= *m);
                }
            }
            let mut m = vec![u32::MAX; nv];
            for (t, &v) in c.support.iter().enumerate() {
                let v = v as usize;
                if v < nv && (seen[v] || c.magnitude[t] >= MIN_MAGNITUDE) {
                    m[v] = t as u32;
                }
            }
            m
        })
        .collect()
}

/// The per-vertex blocks of the normal equations' data term, Σ_k w_k a_k a_kᵀ over the
/// expressions whose mask holds the vertex (row-major, at each block's offset).
fn normal_blocks(
    fit: &LinearFit,
    col: &[u32],
    blocks: &[(usize, usize, usize)],
    vblk: &[usize],
) -> Vec<f64> {
    let nv = fit.n_vertices;
    (0..nv)
        .into_par_iter()
        .flat_map_iter(|v| {
            let mut n = Vec::new();
            for &(e0, nc, _) in &blocks[vblk[v]..vblk[v + 1]] {
                let mut blk = vec![0.0; nc * nc];
                for x in &fit.expressions {
                    if x.weight == 0.0 || !x.mask[v] {
                        continue;
                    }
                    for a in 0..nc {
                        let xa = x.activation[col[e0 + a] as usize];
                        if xa == 0.0 {
                            continue;
                        }
                        for b in 0..nc {
                            blk[a * nc + b] += x.weight * xa * x.activation[col[e0 + b] as usize];
                        }
                    }
                }
                n.extend(blk);
            }
            n
        })
        .collect()
}

impl<'a> System<'a> {
    fn new(
        fit: &'a LinearFit,
        neighbours: &[Vec<u32>],
        o: &PriorOptions,
        ridge: f64,
    ) -> System<'a> {
        let nv = fit.n_vertices;
        let slot_of = column_slots(fit);
        // Groups of columns activated together by some expression.
        let nu = fit.columns.len();
        let mut group = vec![0usize; nu];
        for (gi, g) in column_groups(fit).iter().enumerate() {
            g.iter().for_each(|&u| group[u] = gi);
        }
        let mut order: Vec<usize> = (0..nu).collect();
        order.sort_by_key(|&u| (group[u], u));
        let mut vstart = Vec::with_capacity(nv + 1);
        let mut col = Vec::new();
        let mut slot = Vec::new();
        let mut vblk = Vec::with_capacity(nv + 1);
        let mut blocks = Vec::new();
        let mut noff = 0usize;
        vstart.push(0);
        vblk.push(0);
        for v in 0..nv {
            let mut last_group = usize::MAX;
            for &u in &order {
                if slot_of[u][v] != u32::MAX {
                    if group[u] != last_group {
                        blocks.push((col.len(), 0usize, 0usize));
                        last_group = group[u];
                    }
                    col.push(u as u32);
                    slot.push(slot_of[u][v]);
                    if let Some(b) = blocks.last_mut() {
                        b.1 += 1;
                    }
                }
            }
            for b in &mut blocks[vblk[v]..] {
                b.2 = noff;
                noff += b.1 * b.1;
            }
            vstart.push(col.len());
            vblk.push(blocks.len());
        }
        let n_entries = col.len();
        // entry_of(u, v) through the vertex's entries (few per vertex).
        let entry_of = |u: u32, v: usize| -> Option<u32> {
            (vstart[v]..vstart[v + 1])
                .find(|&e| col[e] == u)
                .map(|e| e as u32)
        };
        let mut nstart = Vec::with_capacity(n_entries + 1);
        let mut nbr = Vec::new();
        let mut diag = Vec::with_capacity(n_entries);
        nstart.push(0);
        for v in 0..nv {
            for e in vstart[v]..vstart[v + 1] {
                for &w in &neighbours[v] {
                    if let Some(f) = entry_of(col[e], w as usize) {
                        nbr.push(f);
                    }
                }
                nstart.push(nbr.len());
                let m = fit.columns[col[e] as usize].magnitude[slot[e] as usize];
                let eta = o.magnitude_weight / (m + o.magnitude_floor).powi(2);
                diag.push(neighbours[v].len() as f64 + eta);
            }
        }
        let normal = normal_blocks(fit, &col, &blocks, &vblk);
        let ws: Vec<f64> = fit
            .expressions
            .iter()
            .map(|x| x.weight)
            .filter(|w| *w > 0.0)
            .collect();
        let wbar = if ws.is_empty() {
            1.0
        } else {
            ws.iter().sum::<f64>() / ws.len() as f64
        };
        System {
            fit,
            vstart,
            col,
            slot,
            nstart,
            nbr,
            diag,
            vblk,
            blocks,
            normal,
            wbar,
            ridge,
            chunks: vertex_chunks(nv),
        }
    }

    fn n_entries(&self) -> usize {
        self.col.len()
    }

    /// Aᵀ W (per coordinate) of data `y` given per expression (3·V each), for `m` columns
    /// laid out as y_k[3v + d] → column d of the first three (m = 3).
    fn at_w(&self, y: &[&[f64]]) -> Vec<f64> {
        let nv = self.fit.n_vertices;
        let mut out = vec![0.0; 3 * self.n_entries()];
        let chunks = vertex_chunks(nv);
        let parts = split_by(&mut out, &chunks, &self.vstart, 3);
        parts.into_par_iter().for_each(|(v0, v1, part)| {
            let base = self.vstart[v0];
            for v in v0..v1 {
                for (x, yk) in self.fit.expressions.iter().zip(y) {
                    if x.weight == 0.0 || !x.mask[v] {
                        continue;
                    }
                    for e in self.vstart[v]..self.vstart[v + 1] {
                        let a = x.activation[self.col[e] as usize];
                        if a != 0.0 {
                            for d in 0..3 {
                                part[3 * (e - base) + d] += x.weight * a * yk[3 * v + d];
                            }
                        }
                    }
                }
            }
        });
        out
    }

    /// ŷ_k = Σ_u a_ku Δ_u at vertex v, coordinate d, of the 3-column solution `x`.
    fn predict(&self, k: usize, v: usize, x: &[f64], m: usize, c: usize) -> f64 {
        let a = &self.fit.expressions[k].activation;
        (self.vstart[v]..self.vstart[v + 1])
            .map(|e| a[self.col[e] as usize] * x[m * e + c])
            .sum()
    }

    /// y = H x for the [`RHS`] right-hand sides (entry-major); returns x·y per column.
    fn apply(&self, lambda: f64, x: &[f64], y: &mut [f64]) -> [f64; RHS] {
        let lam = lambda * self.wbar;
        let parts = split_by(y, &self.chunks, &self.vstart, RHS);
        let dots: Vec<[f64; RHS]> = parts
            .into_par_iter()
            .map(|(v0, v1, part)| {
                let base = self.vstart[v0];
                let mut dot = [0.0; RHS];
                for v in v0..v1 {
                    for &(e0, nc, off) in &self.blocks[self.vblk[v]..self.vblk[v + 1]] {
                        let blk = &self.normal[off..off + nc * nc];
                        for a in 0..nc {
                            let ea = e0 + a;
                            let xa = get4(x, ea);
                            let d = lam * self.diag[ea] + self.ridge;
                            let mut acc = xa.map(|v| d * v);
                            for b in 0..nc {
                                let w = blk[a * nc + b];
                                if w != 0.0 {
                                    let xb = get4(x, e0 + b);
                                    for c in 0..RHS {
                                        acc[c] += w * xb[c];
                                    }
                                }
                            }
                            for &f in &self.nbr[self.nstart[ea]..self.nstart[ea + 1]] {
                                let xf = get4(x, f as usize);
                                for c in 0..RHS {
                                    acc[c] -= lam * xf[c];
                                }
                            }
                            for c in 0..RHS {
                                dot[c] += xa[c] * acc[c];
                            }
                            part[RHS * (ea - base)..RHS * (ea - base + 1)].copy_from_slice(&acc);
                        }
                    }
                }
                dot
            })
            .collect();
        sum4(&dots)
    }

    /// The inverses of the per-vertex blocks N_v + λ diag(prior) (block-Jacobi
    /// preconditioner), row-major in the layout of `normal`, written into `out`.
    fn preconditioner(&self, lambda: f64, out: &mut Vec<f64>) {
        let lam = lambda * self.wbar;
        out.clear();
        out.extend_from_slice(&self.normal);
        // Each chunk's blocks are contiguous in `normal`.
        let mut parts: Vec<(usize, usize, &mut [f64])> = Vec::with_capacity(self.chunks.len());
        let mut rest: &mut [f64] = out;
        for &(v0, v1) in &self.chunks {
            let (b0, b1) = (self.vblk[v0], self.vblk[v1]);
            let len = if b1 > b0 {
                let last = self.blocks[b1 - 1];
                last.2 + last.1 * last.1 - self.blocks[b0].2
            } else {
                0
            };
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
            parts.push((b0, b1, head));
            rest = tail;
        }
        parts.into_par_iter().for_each(|(b0, b1, part)| {
            let base = if b1 > b0 { self.blocks[b0].2 } else { 0 };
            let mut work = Vec::new();
            for &(e0, nc, off) in &self.blocks[b0..b1] {
                let a = &mut part[off - base..off - base + nc * nc];
                for i in 0..nc {
                    a[i * nc + i] += lam * self.diag[e0 + i] + self.ridge + 1e-12 * self.wbar;
                }
                invert_spd_in_place(a, nc, &mut work);
            }
        });
    }

    /// z = P⁻¹ r with the block inverses `pinv`; returns r·z per column.
    fn precondition(&self, pinv: &[f64], r: &[f64], z: &mut [f64]) -> [f64; RHS] {
        let parts = split_by(z, &self.chunks, &self.vstart, RHS);
        let dots: Vec<[f64; RHS]> = parts
            .into_par_iter()
            .map(|(v0, v1, part)| {
                let base = self.vstart[v0];
                let mut dot = [0.0; RHS];
                for v in v0..v1 {
                    for &(e0, nc, off) in &self.blocks[self.vblk[v]..self.vblk[v + 1]] {
                        let blk = &pinv[off..off + nc * nc];
                        for a in 0..nc {
                            let mut acc = [0.0; RHS];
                            for b in 0..nc {
                                let w = blk[a * nc + b];
                                let rb = get4(r, e0 + b);
                                for c in 0..RHS {
                                    acc[c] += w * rb[c];
                                }
                            }
                            let ra = get4(r, e0 + a);
                            for c in 0..RHS {
                                dot[c] += ra[c] * acc[c];
                            }
                            let t = RHS * (e0 + a - base);
                            part[t..t + RHS].copy_from_slice(&acc);
                        }
                    }
                }
                dot
            })
            .collect();
        sum4(&dots)
    }

    /// Solves H x = b for the [`RHS`] right-hand sides by block-Jacobi preconditioned
    /// conjugate gradients from `x` (warm start), each column to ‖r‖ ≤ tol ‖b‖. Returns the
    /// iterations.
    fn solve(&self, lambda: f64, b: &[f64], x: &mut [f64], tol: f64, w: &mut Work) -> usize {
        let n = b.len();
        for v in [&mut w.r, &mut w.z, &mut w.p, &mut w.q] {
            v.resize(n, 0.0);
        }
        self.preconditioner(lambda, &mut w.pinv);
        self.apply(lambda, x, &mut w.r);
        w.r.par_chunks_mut(VEC_CHUNK)
            .zip(b.par_chunks(VEC_CHUNK))
            .for_each(|(r, b)| r.iter_mut().zip(b).for_each(|(r, b)| *r = b - *r));
        let bn = dots4(b, b);
        let mut rn = dots4(&w.r, &w.r);
        let mut rz = self.precondition(&w.pinv, &w.r, &mut w.z);
        w.p.copy_from_slice(&w.z);
        let max_iter = 4000;
        for it in 0..max_iter {
            if (0..RHS).all(|c| rn[c] <= tol * tol * bn[c].max(1e-300)) {
                return it;
            }
            let pq = self.apply(lambda, &w.p, &mut w.q);
            let alpha: [f64; RHS] =
                std::array::from_fn(|c| if pq[c] > 0.0 { rz[c] / pq[c] } else { 0.0 });
            let parts: Vec<[f64; RHS]> = x
                .par_chunks_mut(VEC_CHUNK)
                .zip(w.r.par_chunks_mut(VEC_CHUNK))
                .zip(w.p.par_chunks(VEC_CHUNK).zip(w.q.par_chunks(VEC_CHUNK)))
                .map(|((x, r), (p, q))| {
                    let mut d = [0.0; RHS];
                    for (((x, r), p), q) in x
                        .chunks_exact_mut(RHS)
                        .zip(r.chunks_exact_mut(RHS))
                        .zip(p.chunks_exact(RHS))
                        .zip(q.chunks_exact(RHS))
                    {
                        for c in 0..RHS {
                            x[c] += alpha[c] * p[c];
                            r[c] -= alpha[c] * q[c];
                            d[c] += r[c] * r[c];
                        }
                    }
                    d
                })
                .collect();
            rn = sum4(&parts);
            let rz_new = self.precondition(&w.pinv, &w.r, &mut w.z);
            let beta: [f64; RHS] =
                std::array::from_fn(|c| if rz[c] > 0.0 { rz_new[c] / rz[c] } else { 0.0 });
            w.p.par_chunks_mut(VEC_CHUNK)
                .zip(w.z.par_chunks(VEC_CHUNK))
                .for_each(|(p, z)| {
                    for (p, z) in p.chunks_exact_mut(RHS).zip(z.chunks_exact(RHS)) {
                        for c in 0..RHS {
                            p[c] = z[c] + beta[c] * p[c];
                        }
                    }
                });
            rz = rz_new;
        }
        max_iter
    }
}

/// Buffers of the conjugate-gradient solves, reused across λ.
#[derive(Default)]
struct Work {
    r: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
    pinv: Vec<f64>,
}

fn get4(x: &[f64], e: usize) -> [f64; RHS] {
    let mut o = [0.0; RHS];
    o.copy_from_slice(&x[RHS * e..RHS * (e + 1)]);
    o
}

fn sum4(parts: &[[f64; RHS]]) -> [f64; RHS] {
    let mut s = [0.0; RHS];
    for p in parts {
        for c in 0..RHS {
            s[c] += p[c];
        }
    }
    s
}

/// Parallel work unit of the vector operations (a multiple of [`RHS`]).
const VEC_CHUNK: usize = RHS * 4096;

/// Per column of [`RHS`]-interleaved vectors, Σ_i a[RHS i + c] b[RHS i + c]: fixed chunks
/// summed in order, so the result does not depend on the thread count.
fn dots4(a: &[f64], b: &[f64]) -> [f64; RHS] {
    let parts: Vec<[f64; RHS]> = a
        .par_chunks(VEC_CHUNK)
        .zip(b.par_chunks(VEC_CHUNK))
        .map(|(a, b)| {
            let mut s = [0.0; RHS];
            for (a, b) in a.chunks_exact(RHS).zip(b.chunks_exact(RHS)) {
                for c in 0..RHS {
                    s[c] += a[c] * b[c];
                }
            }
            s
        })
        .collect();
    sum4(&parts)
}

/// Inverts a small SPD block (row-major) in place by Gauss-Jordan elimination without
/// pivoting; a pivot that is not positive (an unknown without data or prior) is replaced by
/// 1, which leaves that unknown unpreconditioned instead of failing.
fn invert_spd_in_place(a: &mut [f64], n: usize, work: &mut Vec<f64>) {
    work.clear();
    work.resize(n * n, 0.0);
    for i in 0..n {
        work[i * n + i] = 1.0;
    }
    for j in 0..n {
        let piv = a[j * n + j];
        let inv = if piv > 1e-300 { 1.0 / piv } else { 1.0 };
        for k in 0..n {
            a[j * n + k] *= inv;
            work[j * n + k] *= inv;
        }
        for i in 0..n {
            if i != j {
                let f = a[i * n + j];
                if f != 0.0 {
                    for k in 0..n {
                        a[i * n + k] -= f * a[j * n + k];
                        work[i * n + k] -= f * work[j * n + k];
                    }
                }
            }
        }
    }
    a.copy_from_slice(work);
}

/// Fixed vertex chunks (parallel work units; results do not depend on the thread count).
fn vertex_chunks(nv: usize) -> Vec<(usize, usize)> {
    const CHUNK: usize = 512;
    (0..nv.div_ceil(CHUNK))
        .map(|i| (i * CHUNK, ((i + 1) * CHUNK).min(nv)))
        .collect()
}

/// Splits an entry-major buffer (`m` values per entry) into the parts of vertex chunks.
fn split_by<'b>(
    buf: &'b mut [f64],
    chunks: &[(usize, usize)],
    vstart: &[usize],
    m: usize,
) -> Vec<(usize, usize, &'b mut [f64])> {
    let mut out = Vec::with_capacity(chunks.len());
    let mut rest = buf;
    for &(v0, v1) in chunks {
        let len = m * (vstart[v1] - vstart[v0]);
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
        out.push((v0, v1, head));
        rest = tail;
    }
    out
}

/// Solves the fit with the prior (and a ridge ρ‖Δ‖², absolute); returns the corrections Δ per
/// unknown entry as θ updates (θ index, value) and the report. `residual_noise` is σ_y, the
/// noise of the residuals r per coordinate (0: the interpolating solve, λ at its smallest).
/// `PriorWeight::Fixed(0.0)` is the plain masked least-squares solve (per vertex).
///
/// With the automatic weight, the problem is solved per group of columns that the expressions
/// activate together (the groups share no unknown and no observation, so they are independent
/// problems): each group gets its own λ by SURE, with its own estimate of what its framework
/// cannot explain (a group with a combination expression the rig reproduces badly is smoothed
/// more than a group of clean single-control captures), and is robust to the expressions that
/// disagree about the shapes they share ([`solve_robust`]). The report sums the groups (λ: the
/// median over the unknowns; `groups` lists each).
pub fn solve(
    fit: &LinearFit,
    neighbours: &[Vec<u32>],
    residual_noise: f64,
    o: &PriorOptions,
    ridge: f64,
) -> (Vec<(usize, f64)>, SmoothReport) {
    if !matches!(o.weight, PriorWeight::Auto) {
        return solve_group(fit, neighbours, residual_noise, o, ridge);
    }
    let groups = column_groups(fit);
    let mut updates = Vec::new();
    let mut report = SmoothReport {
        residual_noise,
        ..Default::default()
    };
    // The groups are independent systems: solved in parallel, gathered in order.
    let solved: Vec<Robust> = groups
        .par_iter()
        .map(|g| {
            let sub = LinearFit {
                n_vertices: fit.n_vertices,
                columns: g.iter().map(|&u| fit.columns[u].clone()).collect(),
                expressions: fit
                    .expressions
                    .iter()
                    .filter(|x| g.iter().any(|&u| x.activation[u] != 0.0))
                    .map(|x| crate::rig::FitExpression {
                        weight: x.weight,
                        activation: g.iter().map(|&u| x.activation[u]).collect(),
                        mask: x.mask.clone(),
                        residual: x.residual.clone(),
                    })
                    .collect(),
            };
            solve_robust(sub, neighbours, residual_noise, o, ridge)
        })
        .collect();
    let mut lambdas: Vec<(f64, usize)> = Vec::new();
    report.expression_weights = vec![1.0; fit.expressions.len()];
    for (g, (u, r, robust)) in groups.iter().zip(solved) {
        let members = (0..fit.expressions.len())
            .filter(|&k| g.iter().any(|&u| fit.expressions[k].activation[u] != 0.0));
        for (k, f) in members.zip(&robust) {
            report.expression_weights[k] = *f;
        }
        updates.extend(u);
        lambdas.push((r.lambda, r.unknowns));
        report.dof += r.dof;
        report.observations += r.observations;
        report.unknowns += r.unknowns;
        report.iterations += r.iterations;
        report.groups.push(GroupReport {
            columns: g.clone(),
            lambda: r.lambda,
            dof: r.dof,
            unknowns: r.unknowns,
            residual_noise: r.residual_noise,
            robust_weights: robust,
        });
        report.curve.extend(r.curve);
    }
    lambdas.sort_by(|a, b| a.0.total_cmp(&b.0));
    let half = report.unknowns / 2;
    let mut acc = 0;
    for (l, n) in lambdas {
        acc += n;
        if acc > half {
            report.lambda = l;
            break;
        }
    }
    report.residual_noise = report
        .groups
        .iter()
        .map(|g| g.residual_noise * g.residual_noise * g.unknowns as f64)
        .sum::<f64>()
        .sqrt()
        / (report.unknowns.max(1) as f64).sqrt();
    (updates, report)
}

/// A group's robust solve: its updates, its report, its expressions' weight factors.
type Robust = (Vec<(usize, f64)>, SmoothReport, Vec<f64>);

/// Scale of the robust weights, in units of the residual noise σ_y: an expression whose fit
/// leaves an RMS residual of `ROBUST_SCALE`·σ_y per coordinate counts half.
pub const ROBUST_SCALE: f64 = 3.0;
/// Re-solves of [`solve_robust`].
const ROBUST_ROUNDS: usize = 2;

/// One group's solve, robust to the expressions that disagree with the others about the
/// shapes they share: where two or more expressions activate the group's columns, each
/// expression's RMS residual e_k per coordinate (over the points its columns reach) after
/// the fit sets its weight factor 1 / (1 + (e_k / (`ROBUST_SCALE` σ_y))²) (Cauchy), and the
/// group is solved again at the λ of the first solve ([`ROBUST_ROUNDS`] times, each factor
/// applied to the original weights). A capture
/// the shared shapes cannot explain (an expression overdone while the combinations that
/// share its shape were not, a combination corrective) then stops pulling the shapes the
/// other captures agree on. A group of one expression, or at σ_y = 0, is solved once.
/// Returns the updates, the report and the weight factors.
fn solve_robust(
    mut fit: LinearFit,
    neighbours: &[Vec<u32>],
    residual_noise: f64,
    o: &PriorOptions,
    ridge: f64,
) -> Robust {
    let (mut updates, mut report) = solve_group(&fit, neighbours, residual_noise, o, ridge);
    let active = fit.expressions.iter().filter(|x| x.weight > 0.0).count();
    if !o.robust || active < 2 || residual_noise <= 0.0 {
        return (updates, report, Vec::new());
    }
    let base: Vec<f64> = fit.expressions.iter().map(|x| x.weight).collect();
    let mut factors = vec![1.0; base.len()];
    let scale = ROBUST_SCALE * residual_noise;
    let fixed = PriorOptions {
        weight: PriorWeight::Fixed(report.lambda),
        ..*o
    };
    for _ in 0..ROBUST_ROUNDS {
        let e = expression_rms(&fit, &updates);
        let next: Vec<f64> = e
            .iter()
            .map(|&x| 1.0 / (1.0 + (x / scale).powi(2)))
            .collect();
        if next.iter().zip(&factors).all(|(a, b)| (a - b).abs() < 0.05) {
            break;
        }
        factors = next;
        for (x, (w, f)) in fit.expressions.iter_mut().zip(base.iter().zip(&factors)) {
            x.weight = w * f;
        }
        // At the λ SURE chose for the first solve (its search, eight solves, is not repeated).
        let curve = std::mem::take(&mut report.curve);
        let (u, r) = solve_group(&fit, neighbours, residual_noise, &fixed, ridge);
        updates = u;
        report = SmoothReport {
            curve,
            iterations: report.iterations + r.iterations,
            dof: r.dof,
            ..report
        };
    }
    (updates, report, factors)
}

/// Per expression: the RMS per coordinate of its residual after the `updates`, over the
/// masked vertices some column it activates reaches.
fn expression_rms(fit: &LinearFit, updates: &[(usize, f64)]) -> Vec<f64> {
    let nv = fit.n_vertices;
    // Δ_u per column, dense over the vertices (θ index → column by offsets).
    let mut order: Vec<usize> = (0..fit.columns.len()).collect();
    order.sort_by_key(|&u| fit.columns[u].offset);
    let mut delta = vec![vec![0.0; 3 * nv]; fit.columns.len()];
    let mut reach = vec![vec![false; nv]; fit.columns.len()];
    for (u, c) in fit.columns.iter().enumerate() {
        for &v in &c.support {
            if (v as usize) < nv {
                reach[u][v as usize] = true;
            }
        }
    }
    for &(i, d) in updates {
        let pos = order.partition_point(|&u| fit.columns[u].offset <= i);
        if pos == 0 {
            continue;
        }
        let u = order[pos - 1];
        let c = &fit.columns[u];
        let slot = (i - c.offset) / 3;
        if let Some(&v) = c.support.get(slot) {
            delta[u][3 * v as usize + (i - c.offset) % 3] = d;
        }
    }
    fit.expressions
        .par_iter()
        .map(|x| {
            let (mut sum, mut count) = (0.0, 0usize);
            for v in 0..nv {
                let reached = (0..fit.columns.len()).any(|u| x.activation[u] != 0.0 && reach[u][v]);
                if !(x.mask[v] && reached) {
                    continue;
                }
                for d in 0..3 {
                    let pred: f64 = (0..fit.columns.len())
                        .map(|u| x.activation[u] * delta[u][3 * v + d])
                        .sum();
                    sum += (x.residual[3 * v + d] - pred).powi(2);
                    count += 1;
                }
            }
            (sum / count.max(1) as f64).sqrt()
        })
        .collect()
}

/// The groups of columns some expression activates together (connected components; columns
/// in ascending order, groups by their first column).
fn column_groups(fit: &LinearFit) -> Vec<Vec<usize>> {
    let nu = fit.columns.len();
    let mut parent: Vec<usize> = (0..nu).collect();
    fn root(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    for x in fit.expressions.iter().filter(|x| x.weight != 0.0) {
        let act: Vec<usize> = (0..nu).filter(|&u| x.activation[u] != 0.0).collect();
        for w in act.windows(2) {
            let (a, b) = (root(&mut parent, w[0]), root(&mut parent, w[1]));
            parent[a.max(b)] = a.min(b);
        }
    }
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut index = vec![usize::MAX; nu];
    for u in 0..nu {
        let r = root(&mut parent, u);
        if index[r] == usize::MAX {
            index[r] = groups.len();
            groups.push(Vec::new());
        }
        groups[index[r]].push(u);
    }
    groups
}

/// One group of [`solve`].
fn solve_group(
    fit: &LinearFit,
    neighbours: &[Vec<u32>],
    residual_noise: f64,
    o: &PriorOptions,
    ridge: f64,
) -> (Vec<(usize, f64)>, SmoothReport) {
    let t0 = std::time::Instant::now();
    let sys = System::new(fit, neighbours, o, ridge);
    tracing::debug!(
        "prior: system of {} entries in {:.2} s",
        sys.n_entries(),
        t0.elapsed().as_secs_f64()
    );
    let ne = sys.n_entries();
    let nv = fit.n_vertices;
    let mut report = SmoothReport {
        unknowns: 3 * ne,
        residual_noise,
        ..Default::default()
    };
    if ne == 0 {
        return (Vec::new(), report);
    }
    let (reach, probes, trace_w) = observations(fit, &sys);
    report.observations = 3 * reach.iter().flatten().filter(|b| **b).count();
    let data: Vec<&[f64]> = fit
        .expressions
        .iter()
        .map(|x| x.residual.as_slice())
        .collect();
    let zs: Vec<&[f64]> = probes.iter().map(|z| z.as_slice()).collect();
    let b_data = sys.at_w(&data);
    let b_probe = sys.at_w(&zs);
    // Four right-hand sides per entry: xyz of the data, then the probe.
    let m = RHS;
    let mut b = vec![0.0; m * ne];
    for e in 0..ne {
        b[m * e..m * e + 3].copy_from_slice(&b_data[3 * e..3 * e + 3]);
        b[m * e + 3] = b_probe[3 * e];
    }
    let mut x = vec![0.0; m * ne];
    let work = std::cell::RefCell::new(Work::default());
    let evaluate = |lambda: f64, x: &mut Vec<f64>, iters: &mut usize, tol: f64| -> (f64, f64) {
        *iters += sys.solve(lambda, &b, x, tol, &mut work.borrow_mut());
        // Per expression in parallel, summed in order.
        let parts: Vec<(f64, f64)> = (0..fit.expressions.len())
            .into_par_iter()
            .map(|k| {
                let xk = &fit.expressions[k];
                let (mut rss, mut tr) = (0.0, 0.0);
                for v in (0..nv).filter(|&v| reach[k][v]) {
                    for d in 0..3 {
                        let yhat = sys.predict(k, v, x, m, d);
                        rss += xk.weight * (xk.residual[3 * v + d] - yhat).powi(2);
                    }
                    tr += xk.weight * probes[k][3 * v] * sys.predict(k, v, x, m, 3);
                }
                (rss, tr)
            })
            .collect();
        parts
            .iter()
            .fold((0.0, 0.0), |(a, b), (r, t)| (a + r, b + 3.0 * t))
    };
    // SURE with the residual noise variance s2.
    let sure = |rss: f64, tr: f64, s2: f64| rss - s2 * trace_w + 2.0 * s2 * tr;
    let s2_capture = residual_noise * residual_noise;
    let lambda = match o.weight {
        PriorWeight::Fixed(l) => {
            let (rss, df) = evaluate(l, &mut x, &mut report.iterations, FINAL_TOL);
            report.curve.push(CurvePoint {
                lambda: l,
                sure: sure(rss, df, s2_capture),
                rss,
                dof: df,
            });
            l
        }
        PriorWeight::Auto => sure_search(&evaluate, &mut x, &mut report, s2_capture, trace_w),
    };
    tracing::debug!(
        "prior: λ = {lambda:.3} after {} solves, {} iterations, {:.2} s",
        report.curve.len(),
        report.iterations,
        t0.elapsed().as_secs_f64()
    );
    report.lambda = lambda;
    report.dof = report
        .curve
        .iter()
        .rev()
        .find(|c| c.lambda == lambda)
        .map_or(0.0, |c| c.dof / sys.wbar);
    let mut updates = Vec::with_capacity(3 * ne);
    for e in 0..ne {
        let c = &fit.columns[sys.col[e] as usize];
        let base = c.offset + 3 * sys.slot[e] as usize;
        for d in 0..3 {
            updates.push((base + d, x[m * e + d]));
        }
    }
    (updates, report)
}

/// Per expression, the masked points an unknown column reaches (the observations); one
/// Rademacher probe on their x coordinates (the three coordinates share one matrix, so
/// tr(W S) of all three is three times that of one); and tr W over all coordinates.
type Observations = (Vec<Vec<bool>>, Vec<Vec<f64>>, f64);
fn observations(fit: &LinearFit, sys: &System) -> Observations {
    let nv = fit.n_vertices;
    let reach: Vec<Vec<bool>> = fit
        .expressions
        .iter()
        .map(|x| {
            (0..nv)
                .map(|v| {
                    x.weight > 0.0
                        && x.mask[v]
                        && (sys.vstart[v]..sys.vstart[v + 1])
                            .any(|e| x.activation[sys.col[e] as usize] != 0.0)
                })
                .collect()
        })
        .collect();
    let trace_w: f64 = fit
        .expressions
        .iter()
        .zip(&reach)
        .map(|(x, r)| 3.0 * x.weight * r.iter().filter(|b| **b).count() as f64)
        .sum();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5e1f);
    let probes: Vec<Vec<f64>> = reach
        .iter()
        .map(|r| {
            let mut z = vec![0.0; 3 * nv];
            for v in 0..nv {
                let s: bool = rng.gen();
                if r[v] {
                    z[3 * v] = if s { 1.0 } else { -1.0 };
                }
            }
            z
        })
        .collect();
    (reach, probes, trace_w)
}

/// Residual sums and tr(W S) of a solve at λ: `(λ, x, iterations, tolerance) → (rss, tr)`.
type Evaluate<'a> = dyn Fn(f64, &mut Vec<f64>, &mut usize, f64) -> (f64, f64) + 'a;

/// The automatic λ of [`solve_group`]: the minimiser of SURE over [`LAMBDA_GRID`], with the
/// residual noise variance the larger of `s2_capture` and the regression estimate; `x` ends
/// as the solve at that λ, every λ tried goes into `report.curve`.
fn sure_search(
    evaluate: &Evaluate,
    x: &mut Vec<f64>,
    report: &mut SmoothReport,
    s2_capture: f64,
    trace_w: f64,
) -> f64 {
    let sure = |rss: f64, tr: f64, s2: f64| rss - s2 * trace_w + 2.0 * s2 * tr;
    // The residual noise SURE works with: the captures' noise, or, when larger, what
    // the nearly unregularised fit leaves unexplained per remaining degree of freedom
    // (s² = RSS/(tr W − dof), the regression estimate of σ²): no rig of the framework
    // reproduces a performer exactly (response curves, correctives, mistakes), and
    // that mismatch is fitted as if it were noise.
    let (lo_l, hi_l) = (LAMBDA_GRID.1, LAMBDA_GRID.0);
    let (rss0, df0) = evaluate(lo_l, x, &mut report.iterations, SEARCH_TOL);
    let s2 = s2_capture.max(rss0 / (trace_w - df0).max(1.0));
    report.residual_noise = s2.sqrt();
    report.curve.push(CurvePoint {
        lambda: lo_l,
        sure: sure(rss0, df0, s2),
        rss: rss0,
        dof: df0,
    });
    x.iter_mut().for_each(|v| *v = 0.0);
    // Decades from λ = 100 down until SURE rises (up instead when the first is best),
    // then the half decades on either side of the best, then a parabola in log λ
    // through the best three; warm-started solves to SEARCH_TOL, the last to FINAL_TOL.
    let mut tried: Vec<CurvePoint> = Vec::new();
    let mut eval = |l: f64, x: &mut Vec<f64>, it: &mut usize| -> f64 {
        let (rss, df) = evaluate(l, x, it, SEARCH_TOL);
        let v = sure(rss, df, s2);
        tried.push(CurvePoint {
            lambda: l,
            sure: v,
            rss,
            dof: df,
        });
        v
    };
    let mut best = (eval(100.0, x, &mut report.iterations), 100.0);
    let mut best_x = x.clone();
    for dir in [0.1, 10.0] {
        let mut l = best.1 * dir;
        let mut moved = false;
        while (lo_l..=hi_l).contains(&l) {
            let v = eval(l, x, &mut report.iterations);
            if v >= best.0 {
                break;
            }
            best = (v, l);
            best_x.copy_from_slice(x);
            moved = true;
            l *= dir;
        }
        if moved {
            break;
        }
        x.copy_from_slice(&best_x);
    }
    let l0 = best.1;
    let mut vals = vec![(l0, best.0)];
    for f in [10f64.sqrt(), 1.0 / 10f64.sqrt()] {
        let l = l0 * f;
        if (lo_l..=hi_l).contains(&l) {
            let mut x2 = best_x.clone();
            let v = eval(l, &mut x2, &mut report.iterations);
            vals.push((l, v));
            if v < best.0 {
                best = (v, l);
                best_x = x2;
            }
        }
    }
    if vals.len() == 3 {
        // log10 λ of the three points: l0, l0 + 0.5, l0 − 0.5.
        let (f1, fu, fd) = (vals[0].1, vals[1].1, vals[2].1);
        let den = fu - 2.0 * f1 + fd;
        if den > 0.0 {
            let t = (0.5 * (fd - fu) / den).clamp(-1.0, 1.0);
            let l = 10f64.powf(l0.log10() + 0.5 * t);
            let mut x2 = best_x.clone();
            let v = eval(l, &mut x2, &mut report.iterations);
            if v < best.0 {
                best = (v, l);
                best_x = x2;
            }
        }
    }
    *x = best_x;
    report.curve.extend(tried);
    let (rss, df) = evaluate(best.1, x, &mut report.iterations, FINAL_TOL);
    report.curve.push(CurvePoint {
        lambda: best.1,
        sure: sure(rss, df, s2),
        rss,
        dof: df,
    });
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::{FitColumn, FitExpression};

    /// A `w × h` grid of vertices with 4-neighbour edges.
    fn grid(w: usize, h: usize) -> Vec<Vec<u32>> {
        let id = |x: usize, y: usize| (y * w + x) as u32;
        (0..w * h)
            .map(|v| {
                let (x, y) = (v % w, v / w);
                let mut nb = Vec::new();
                if x > 0 {
                    nb.push(id(x - 1, y));
                }
                if x + 1 < w {
                    nb.push(id(x + 1, y));
                }
                if y > 0 {
                    nb.push(id(x, y - 1));
                }
                if y + 1 < h {
                    nb.push(id(x, y + 1));
                }
                nb.sort_unstable();
                nb
            })
            .collect()
    }

    fn gauss(rng: &mut rand_chacha::ChaCha8Rng) -> f64 {
        let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = rng.gen_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// Two columns on overlapping halves of a grid, three expressions (each alone, both
    /// together); residuals = a smooth field per column times the activations, plus noise.
    fn problem(w: usize, h: usize, noise: f64, seed: u64) -> (LinearFit, Vec<Vec<f64>>) {
        let nv = w * h;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let supports: [Vec<u32>; 2] = [
            (0..nv as u32)
                .filter(|v| (*v as usize % w) < 2 * w / 3)
                .collect(),
            (0..nv as u32)
                .filter(|v| (*v as usize % w) >= w / 3)
                .collect(),
        ];
        // The true correction of each column (3 coordinates), smooth and zero off its support.
        let truth: Vec<Vec<f64>> = (0..2)
            .map(|u| {
                let mut t = vec![0.0; 3 * nv];
                for &v in &supports[u] {
                    let (x, y) = ((v as usize % w) as f64, (v as usize / w) as f64);
                    let f = (std::f64::consts::PI * x / w as f64).sin()
                        * (std::f64::consts::PI * y / h as f64).sin();
                    for d in 0..3 {
                        t[3 * v as usize + d] = 0.1 * f * (1.0 + d as f64 + u as f64);
                    }
                }
                t
            })
            .collect();
        let acts = [[1.0, 0.0], [0.0, 1.0], [0.7, 0.6]];
        let expressions = acts
            .iter()
            .map(|a| FitExpression {
                weight: 1.0,
                activation: a.to_vec(),
                mask: vec![true; nv],
                residual: (0..3 * nv)
                    .map(|i| a[0] * truth[0][i] + a[1] * truth[1][i] + noise * gauss(&mut rng))
                    .collect(),
            })
            .collect();
        let mut off = 0;
        let columns = supports
            .iter()
            .map(|s| {
                let c = FitColumn {
                    support: s.clone(),
                    offset: off,
                    magnitude: vec![1.0; s.len()],
                };
                off += 3 * s.len();
                c
            })
            .collect();
        (
            LinearFit {
                n_vertices: nv,
                columns,
                expressions,
            },
            truth,
        )
    }

    /// The dense normal equations of the same problem, solved by faer.
    fn dense_solution(
        fit: &LinearFit,
        nb: &[Vec<u32>],
        o: &PriorOptions,
        lambda: f64,
        ridge: f64,
    ) -> Vec<f64> {
        let nv = fit.n_vertices;
        let idx: Vec<(usize, usize)> = fit
            .columns
            .iter()
            .enumerate()
            .flat_map(|(u, c)| c.support.iter().map(move |&v| (u, v as usize)))
            .collect();
        let pos = |u: usize, v: usize| idx.iter().position(|&e| e == (u, v));
        let n = idx.len();
        let mut h = faer::Mat::<f64>::zeros(n, n);
        let mut b = faer::Mat::<f64>::zeros(n, 3);
        for (i, &(u, v)) in idx.iter().enumerate() {
            for x in &fit.expressions {
                for (k, &(u2, v2)) in idx.iter().enumerate() {
                    if v2 == v && x.mask[v] {
                        h[(i, k)] += x.weight * x.activation[u] * x.activation[u2];
                    }
                }
                for d in 0..3 {
                    b[(i, d)] += x.weight * x.activation[u] * x.residual[3 * v + d];
                }
            }
            let m = fit.columns[u].magnitude[fit.columns[u]
                .support
                .iter()
                .position(|&s| s as usize == v)
                .unwrap()];
            let eta = o.magnitude_weight / (m + o.magnitude_floor).powi(2);
            h[(i, i)] += lambda * (nb[v].len() as f64 + eta) + ridge;
            for &w in &nb[v] {
                if let Some(k) = pos(u, w as usize) {
                    h[(i, k)] -= lambda;
                }
            }
        }
        let x = crate::linalg::sym_solve_mat(&h, &b, 1e-14);
        let mut out = vec![0.0; 3 * n];
        for i in 0..n {
            for d in 0..3 {
                out[3 * i + d] = x[(i, d)];
            }
        }
        let _ = nv;
        out
    }

    fn as_fields(fit: &LinearFit, updates: &[(usize, f64)]) -> Vec<Vec<f64>> {
        let nv = fit.n_vertices;
        fit.columns
            .iter()
            .map(|c| {
                let mut f = vec![0.0; 3 * nv];
                for &(i, d) in updates {
                    if i >= c.offset && i < c.offset + 3 * c.support.len() {
                        let t = (i - c.offset) / 3;
                        f[3 * c.support[t] as usize + (i - c.offset) % 3] = d;
                    }
                }
                f
            })
            .collect()
    }

    #[test]
    fn conjugate_gradients_match_the_dense_normal_equations() {
        let (w, h) = (9, 7);
        let nb = grid(w, h);
        let (fit, _) = problem(w, h, 0.01, 1);
        let o = PriorOptions {
            magnitude_weight: 0.3,
            ..Default::default()
        };
        for lambda in [0.0, 0.05, 2.0, 30.0] {
            let (upd, rep) = solve(
                &fit,
                &nb,
                0.01,
                &PriorOptions {
                    weight: PriorWeight::Fixed(lambda),
                    ..o
                },
                1e-6,
            );
            let dense = dense_solution(&fit, &nb, &o, lambda, 1e-6);
            // `solve` lists the entries vertex-major; compare by θ index.
            let mut mine = vec![0.0; dense.len()];
            for (i, d) in upd {
                mine[i] = d;
            }
            let err = mine
                .iter()
                .zip(&dense)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let scale = dense.iter().map(|x| x.abs()).fold(0.0, f64::max);
            assert!(
                err < 1e-3 * scale,
                "λ = {lambda}: max error {err} (scale {scale}), {rep:?}"
            );
        }
    }

    #[test]
    fn sure_smooths_noise_and_not_clean_data() {
        let (w, h) = (24, 20);
        let nb = grid(w, h);
        let err = |fit: &LinearFit, upd: &[(usize, f64)], truth: &[Vec<f64>]| -> f64 {
            let got = as_fields(fit, upd);
            got.iter()
                .zip(truth)
                .map(|(g, t)| g.iter().zip(t).map(|(a, b)| (a - b).powi(2)).sum::<f64>())
                .sum::<f64>()
                .sqrt()
        };
        let o = PriorOptions::default();
        let (noisy, truth) = problem(w, h, 0.03, 2);
        let (auto, rep) = solve(&noisy, &nb, 0.03, &o, 1e-9);
        let fixed = |l: f64| {
            let w = PriorOptions {
                weight: PriorWeight::Fixed(l),
                ..o
            };
            err(&noisy, &solve(&noisy, &nb, 0.03, &w, 1e-9).0, &truth)
        };
        let (e_auto, e_interp) = (err(&noisy, &auto, &truth), fixed(0.0));
        assert!(
            e_auto < 0.7 * e_interp,
            "the prior must remove much of the noise: {e_auto} vs {e_interp} interpolating ({rep:?})"
        );
        // SURE's λ is close to the best λ by the (here known) true error.
        let best = (0..=12)
            .map(|i| fixed(10f64.powf(-2.0 + 0.25 * i as f64)))
            .fold(f64::INFINITY, f64::min);
        assert!(
            e_auto < 1.15 * best,
            "SURE's λ: {e_auto}, best λ on a grid: {best}"
        );
        // Noise-free data that the model explains exactly: SURE has nothing to smooth.
        let (clean, truth) = problem(w, h, 0.0, 3);
        let (auto, rep0) = solve(&clean, &nb, 0.0, &o, 1e-9);
        assert!(
            rep0.lambda < rep.lambda,
            "{} vs {}",
            rep0.lambda,
            rep.lambda
        );
        let scale = truth.iter().flatten().map(|x| x * x).sum::<f64>().sqrt();
        assert!(err(&clean, &auto, &truth) < 0.02 * scale);
    }
    /// An expression that disagrees with the others about a shape they share (here column 0
    /// seen alone twice and once 1.4 times as strong) gets the smallest weight, and the shape
    /// follows the captures that agree: closer to the truth than the plain fit.
    #[test]
    fn the_robust_reweighting_sides_with_the_captures_that_agree() {
        let (w, h) = (20, 16);
        let nb = grid(w, h);
        let (mut fit, truth) = problem(w, h, 0.01, 5);
        let mut again = fit.expressions[0].clone();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for (r, t) in again.residual.iter_mut().zip(&truth[0]) {
            *r = t + 0.01 * gauss(&mut rng);
        }
        // Expression 0 overdone: 1.4 times its column.
        for (r, t) in fit.expressions[0].residual.iter_mut().zip(&truth[0]) {
            *r += 0.4 * t;
        }
        fit.expressions.push(again);
        let o = PriorOptions::default();
        let err0 = |upd: &[(usize, f64)]| -> f64 {
            let got = as_fields(&fit, upd);
            got[0]
                .iter()
                .zip(&truth[0])
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let (plain, _) = solve_group(&fit, &nb, 0.01, &o, 1e-9);
        let (robust, _, factors) = solve_robust(fit.clone(), &nb, 0.01, &o, 1e-9);
        assert_eq!(factors.len(), 4);
        let lowest = (0..4)
            .min_by(|a, b| factors[*a].total_cmp(&factors[*b]))
            .unwrap();
        assert_eq!(lowest, 0, "weights {factors:?}");
        assert!(factors[0] < 0.5 && factors[3] > 0.5, "weights {factors:?}");
        let (e_plain, e_robust) = (err0(&plain), err0(&robust));
        assert!(
            e_robust < 0.75 * e_plain,
            "robust {e_robust} vs plain {e_plain}"
        );
        // Through `solve` (one group here) the same weights, per expression of the fit.
        let (_, rep) = solve(&fit, &nb, 0.01, &o, 1e-9);
        assert_eq!(rep.expression_weights, factors);
    }
}
