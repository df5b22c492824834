//! The pointwise MLP of the neural model, fused: its forward pass and a hand-derived
//! backward pass on preallocated buffers, generic over f32 (training, inference) and f64
//! (gradient checks), with faer's GEMM and no autograd framework.
//!
//! Takes the layer weights (`[in, out]` row-major, as model files store them), a
//! [`Normalisation`] and a raw row-major `N × F` feature matrix; hands on nodal `k, c`
//! (f64) in an [`MlpWorkspace`] and, given upstream gradients `(ḡ_k, ḡ_c)` of a scalar
//! loss, the parameter gradient `Jᵀ ḡ` laid out as the weights. Hidden layers are
//! `h = silu(z)`, `z = a W + b`; the heads are `softplus(o) + COEFFICIENT_FLOOR`. The
//! workspace keeps, per hidden layer, `h` and `s = σ(z)`, so that the backward pass
//! needs no transcendental: `silu'(z) = s + h (1 − s)` and `softplus'(o) = σ(o)`.
//! Activations are column-major `N × width`; buffers grow to the largest batch seen and
//! are then reused, so repeated steps allocate nothing large.

use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub};

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::ModelError;

/// Lower bound added to both softplus heads, so `k, c ≥ 1e-3` whatever the weights.
pub const COEFFICIENT_FLOOR: f64 = 1e-3;
/// Smallest standard deviation used to standardise a feature (a constant feature is
/// centred, not blown up).
pub(crate) const MIN_FEATURE_STD: f64 = 1e-8;

/// Per-feature standardisation `x' = (x − mean) / std`, measured on the training set.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    /// Mean of each feature column.
    pub mean: Vec<f64>,
    /// Standard deviation of each feature column (at least 1e-8).
    pub std: Vec<f64>,
}

impl Normalisation {
    /// The identity standardisation for `inputs` features.
    pub fn identity(inputs: usize) -> Self {
        Self {
            mean: vec![0.0; inputs],
            std: vec![1.0; inputs],
        }
    }

    /// Mean and standard deviation of each column over all rows of the row-major
    /// matrices `blocks` (each `rows × cols`).
    pub fn measure<'a>(cols: usize, blocks: impl IntoIterator<Item = &'a [f64]>) -> Self {
        let mut sum = vec![0.0; cols];
        let mut sum2 = vec![0.0; cols];
        let mut count = 0usize;
        for block in blocks {
            for row in block.chunks_exact(cols) {
                for (j, &x) in row.iter().enumerate() {
                    sum[j] += x;
                    sum2[j] += x * x;
                }
                count += 1;
            }
        }
        let n = count.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sum2
            .iter()
            .zip(&mean)
            .map(|(s2, m)| (s2 / n - m * m).max(0.0).sqrt().max(MIN_FEATURE_STD))
            .collect();
        Self { mean, std }
    }
}

/// `softplus(x) = max(x, 0) + ln(1 + e^{−|x|})`, stable for large |x|.
pub fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// Elements per parallel chunk of the element-wise passes.
const CHUNK: usize = 1 << 14;

/// Rows per block of the row-parallel passes: a parallel [`Mlp::forward`] of at least
/// two blocks' rows cuts them into blocks that run the whole network alone, each on one
/// thread with sequential GEMMs (rows are independent; the weight gradients of the
/// blocks are summed), instead of splitting every GEMM across the threads, whose
/// barriers spin and stall when another process holds a core.
const BLOCK_ROWS: usize = 4096;

/// At most this many row blocks per thread, so that work stealing evens out the blocks
/// of a thread that lost its core for a while.
const BLOCKS_PER_THREAD: usize = 4;

/// The row ranges of a blocked pass over `rows` rows with `par`, or none (one block).
fn row_blocks(rows: usize, par: Par) -> Vec<(usize, usize)> {
    let threads = par.degree();
    if threads <= 1 || rows < 2 * BLOCK_ROWS {
        return Vec::new();
    }
    let count = rows.div_ceil(BLOCK_ROWS).min(threads * BLOCKS_PER_THREAD);
    (0..count)
        .map(|b| (b * rows / count, (b + 1) * rows / count))
        .collect()
}

/// The scalar types the fused network runs in (f32, f64).
pub trait Real:
    faer::traits::ComplexField
    + Copy
    + Send
    + Sync
    + PartialOrd
    + Add<Output = Self>
    + AddAssign
    + Sub<Output = Self>
    + Mul<Output = Self>
    + MulAssign
    + Div<Output = Self>
    + Neg<Output = Self>
    + 'static
{
    /// 0.
    const ZERO: Self;
    /// 1.
    const ONE: Self;
    /// `x` rounded to this type.
    fn of(x: f64) -> Self;
    /// As f64.
    fn wide(self) -> f64;
    /// `eˣ`.
    fn exp(self) -> Self;
    /// [`Mlp::forward`], instantiated in this crate: the generic passes then run at this
    /// crate's optimisation level (3 in every profile) whatever the caller's is, since a
    /// generic function is otherwise compiled in the crate that calls it.
    #[doc(hidden)]
    fn mlp_forward(
        mlp: &Mlp<Self>,
        norm: &Normalisation,
        data: &[f64],
        rows: usize,
        ws: &mut MlpWorkspace<Self>,
        par: Par,
    ) -> Result<(), ModelError>;
    /// [`Mlp::backward`], instantiated in this crate (see [`Real::mlp_forward`]).
    #[doc(hidden)]
    fn mlp_backward(
        mlp: &Mlp<Self>,
        ws: &mut MlpWorkspace<Self>,
        bar_k: &[f64],
        bar_c: &[f64],
        grads: &mut Mlp<Self>,
        par: Par,
    ) -> Result<(), ModelError>;
}

/// The [`Real`] methods that route the passes to this crate's instances.
macro_rules! instantiate_passes {
    () => {
        #[inline(never)]
        fn mlp_forward(
            mlp: &Mlp<Self>,
            norm: &Normalisation,
            data: &[f64],
            rows: usize,
            ws: &mut MlpWorkspace<Self>,
            par: Par,
        ) -> Result<(), ModelError> {
            mlp.forward_blocked(norm, data, rows, ws, par)
        }
        #[inline(never)]
        fn mlp_backward(
            mlp: &Mlp<Self>,
            ws: &mut MlpWorkspace<Self>,
            bar_k: &[f64],
            bar_c: &[f64],
            grads: &mut Mlp<Self>,
            par: Par,
        ) -> Result<(), ModelError> {
            mlp.backward_blocked(ws, bar_k, bar_c, grads, par)
        }
    };
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline(always)]
    fn of(x: f64) -> Self {
        x as f32
    }
    #[inline(always)]
    fn wide(self) -> f64 {
        f64::from(self)
    }
    /// A branch-free `eˣ` that vectorises (the SiLU gates spend most of their time
    /// here): `x = n ln 2 + r` with `|r| ≤ ½ ln 2` (Cody–Waite split of ln 2), `eʳ` by
    /// its degree-6 Taylor polynomial (truncation ≤ 1.2e-7, about f32's rounding), and
    /// `2ⁿ` assembled in the exponent bits. The argument is clamped to [−87, 88], where
    /// `eˣ` is a normal f32, so the result saturates instead of overflowing.
    #[inline(always)]
    fn exp(self) -> Self {
        const ROUNDER: f32 = 12_582_912.0; // 1.5 · 2²³: adding it rounds to an integer.
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        let x = self.clamp(-87.0, 88.0);
        let t = x * std::f32::consts::LOG2_E + ROUNDER;
        let n = t - ROUNDER;
        let r = x - n * LN2_HI - n * LN2_LO;
        let p = 1.0
            + r * (1.0
                + r * (0.5
                    + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
        let exponent = (t.to_bits() as i32 - ROUNDER.to_bits() as i32 + 127) << 23;
        p * f32::from_bits(exponent as u32)
    }
    instantiate_passes!();
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline(always)]
    fn of(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn wide(self) -> f64 {
        self
    }
    #[inline(always)]
    fn exp(self) -> Self {
        f64::exp(self)
    }
    instantiate_passes!();
}

/// One dense layer `a ↦ a W + b`.
#[derive(Debug, Clone, PartialEq)]
pub struct Layer<T> {
    /// Inputs.
    pub fan_in: usize,
    /// Outputs.
    pub fan_out: usize,
    /// `W`, `[fan_in, fan_out]` row-major.
    pub weight: Vec<T>,
    /// `b`, `[fan_out]`.
    pub bias: Vec<T>,
}

impl<T: Real> Layer<T> {
    fn weight_ref(&self) -> MatRef<'_, T> {
        MatRef::from_row_major_slice(&self.weight, self.fan_in, self.fan_out)
    }
}

/// The MLP: hidden layers with SiLU, then a linear layer to the two heads `(k, c)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp<T> {
    layers: Vec<Layer<T>>,
}

impl<T: Real> Mlp<T> {
    /// The network of `layers` (at least one; widths must chain, the last must have two
    /// outputs, weight and bias lengths must match the widths).
    pub fn new(layers: Vec<Layer<T>>) -> Result<Self, ModelError> {
        let bad = |reason: String| ModelError::Encode { reason };
        let Some(last) = layers.last() else {
            return Err(bad("a network needs at least one layer".into()));
        };
        if last.fan_out != 2 {
            return Err(bad(format!("{} outputs, expected 2", last.fan_out)));
        }
        for (l, layer) in layers.iter().enumerate() {
            if layer.weight.len() != layer.fan_in * layer.fan_out
                || layer.bias.len() != layer.fan_out
            {
                return Err(bad(format!("layer {l} has misshapen weights")));
            }
            if l > 0 && layers[l - 1].fan_out != layer.fan_in {
                return Err(bad(format!(
                    "layer {l} does not take layer {}'s outputs",
                    l - 1
                )));
            }
        }
        Ok(Self { layers })
    }

    /// The layers, input first.
    pub fn layers(&self) -> &[Layer<T>] {
        &self.layers
    }

    /// Every parameter tensor, flat (weight then bias of each layer, as files store them).
    pub fn parameters(&self) -> impl Iterator<Item = &[T]> {
        self.layers
            .iter()
            .flat_map(|l| [l.weight.as_slice(), l.bias.as_slice()])
    }

    /// Every parameter tensor, flat and mutable, in [`Mlp::parameters`] order.
    pub fn parameters_mut(&mut self) -> impl Iterator<Item = &mut [T]> {
        self.layers
            .iter_mut()
            .flat_map(|l| [l.weight.as_mut_slice(), l.bias.as_mut_slice()])
    }

    /// The shape of each of [`Mlp::parameters`]: `[in, out]` and `[out]` per layer.
    pub fn parameter_shapes(&self) -> Vec<Vec<usize>> {
        self.layers
            .iter()
            .flat_map(|l| [vec![l.fan_in, l.fan_out], vec![l.fan_out]])
            .collect()
    }

    /// Number of input features.
    pub fn inputs(&self) -> usize {
        self.layers.first().map_or(0, |l| l.fan_in)
    }

    /// A network of the same shape with every parameter zero (a gradient buffer).
    pub fn zeros_like(&self) -> Self {
        Self {
            layers: self
                .layers
                .iter()
                .map(|l| Layer {
                    fan_in: l.fan_in,
                    fan_out: l.fan_out,
                    weight: vec![T::ZERO; l.weight.len()],
                    bias: vec![T::ZERO; l.bias.len()],
                })
                .collect(),
        }
    }

    /// Runs the network on the raw row-major `rows × inputs` matrix `data`,
    /// standardised by `norm`; `ws.k()` and `ws.c()` then hold the coefficients and `ws`
    /// what [`Mlp::backward`] needs. A parallel `par` over many rows runs row blocks
    /// ([`BLOCK_ROWS`]) in parallel, each sequentially.
    pub fn forward(
        &self,
        norm: &Normalisation,
        data: &[f64],
        rows: usize,
        ws: &mut MlpWorkspace<T>,
        par: Par,
    ) -> Result<(), ModelError> {
        T::mlp_forward(self, norm, data, rows, ws, par)
    }

    /// [`Mlp::forward`]: the blocks of [`row_blocks`] in parallel, or one pass.
    fn forward_blocked(
        &self,
        norm: &Normalisation,
        data: &[f64],
        rows: usize,
        ws: &mut MlpWorkspace<T>,
        par: Par,
    ) -> Result<(), ModelError> {
        let cols = self.inputs();
        if data.len() != rows * cols || norm.mean.len() != cols || norm.std.len() != cols {
            return Err(ModelError::FeatureShape {
                expected_cols: cols,
                rows,
                len: data.len(),
            });
        }
        let blocks = row_blocks(rows, par);
        if blocks.is_empty() {
            ws.blocks.clear();
            return self.forward_pass(norm, data, rows, ws, par);
        }
        ws.parts.resize_with(blocks.len(), MlpWorkspace::new);
        ws.parts
            .par_iter_mut()
            .zip(blocks.par_iter())
            .try_for_each(|(part, &(start, end))| {
                self.forward_pass(
                    norm,
                    &data[start * cols..end * cols],
                    end - start,
                    part,
                    Par::Seq,
                )
            })?;
        if ws.k.len() < rows {
            ws.k.resize(rows, 0.0);
            ws.c.resize(rows, 0.0);
        }
        for (part, &(start, end)) in ws.parts.iter().zip(&blocks) {
            ws.k[start..end].copy_from_slice(part.k());
            ws.c[start..end].copy_from_slice(part.c());
        }
        ws.rows = rows;
        ws.blocks = blocks;
        Ok(())
    }

    /// One forward pass over all of `data` in `ws` (shapes checked by the caller).
    fn forward_pass(
        &self,
        norm: &Normalisation,
        data: &[f64],
        rows: usize,
        ws: &mut MlpWorkspace<T>,
        par: Par,
    ) -> Result<(), ModelError> {
        let cols = self.inputs();
        ws.reserve(self, rows);
        let input = &mut ws.input[..rows * cols];
        for (j, column) in input.chunks_exact_mut(rows).enumerate() {
            let (mean, std) = (norm.mean[j], norm.std[j]);
            for (i, v) in column.iter_mut().enumerate() {
                *v = T::of((data[i * cols + j] - mean) / std);
            }
        }
        let hidden = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let (before, rest) = ws.hidden.split_at_mut(l);
            let a = match before.last() {
                Some(h) => &h[..rows * layer.fan_in],
                None => &ws.input[..rows * cols],
            };
            let a = MatRef::from_column_major_slice(a, rows, layer.fan_in);
            let z = if l < hidden {
                &mut rest[0][..rows * layer.fan_out]
            } else {
                &mut ws.out[..rows * 2]
            };
            for (column, &b) in z.chunks_exact_mut(rows).zip(&layer.bias) {
                column.fill(b);
            }
            let zm = MatMut::from_column_major_slice_mut(&mut *z, rows, layer.fan_out);
            matmul(zm, Accum::Add, a, layer.weight_ref(), T::ONE, par);
            if l < hidden {
                let gate = &mut ws.gate[l][..rows * layer.fan_out];
                elementwise(z, gate, par, |h, s| {
                    let sig = T::ONE / (T::ONE + (-*h).exp());
                    *s = sig;
                    *h *= sig;
                });
            }
        }
        for i in 0..rows {
            ws.k[i] = softplus(ws.out[i].wide()) + COEFFICIENT_FLOOR;
            ws.c[i] = softplus(ws.out[rows + i].wide()) + COEFFICIENT_FLOOR;
        }
        ws.rows = rows;
        Ok(())
    }

    /// The gradient `Σ_i ḡ_k,i ∂k_i/∂θ + ḡ_c,i ∂c_i/∂θ` of the last [`Mlp::forward`] in
    /// `ws`, written into `grads` (a network of this shape, e.g. [`Mlp::zeros_like`]).
    pub fn backward(
        &self,
        ws: &mut MlpWorkspace<T>,
        bar_k: &[f64],
        bar_c: &[f64],
        grads: &mut Mlp<T>,
        par: Par,
    ) -> Result<(), ModelError> {
        T::mlp_backward(self, ws, bar_k, bar_c, grads, par)
    }

    /// True when `other` has this network's layer widths.
    fn same_shape(&self, other: &Mlp<T>) -> bool {
        other.layers.len() == self.layers.len()
            && other
                .layers
                .iter()
                .zip(&self.layers)
                .all(|(g, l)| g.fan_in == l.fan_in && g.fan_out == l.fan_out)
    }

    /// [`Mlp::backward`] over the blocks of the last forward pass (each into a gradient
    /// of its own, then summed), or one pass.
    fn backward_blocked(
        &self,
        ws: &mut MlpWorkspace<T>,
        bar_k: &[f64],
        bar_c: &[f64],
        grads: &mut Mlp<T>,
        par: Par,
    ) -> Result<(), ModelError> {
        if ws.blocks.is_empty() {
            return self.backward_pass(ws, bar_k, bar_c, grads, par);
        }
        let rows = ws.rows;
        if bar_k.len() != rows || bar_c.len() != rows || !self.same_shape(grads) {
            return self.backward_pass(ws, bar_k, bar_c, grads, par);
        }
        let count = ws.blocks.len();
        if ws.part_grads.len() != count || !ws.part_grads.iter().all(|g| self.same_shape(g)) {
            ws.part_grads = (0..count).map(|_| self.zeros_like()).collect();
        }
        let blocks = &ws.blocks;
        ws.parts[..count]
            .par_iter_mut()
            .zip(ws.part_grads.par_iter_mut())
            .zip(blocks.par_iter())
            .try_for_each(|((part, g), &(start, end))| {
                self.backward_pass(part, &bar_k[start..end], &bar_c[start..end], g, Par::Seq)
            })?;
        for (l, layer) in grads.layers.iter_mut().enumerate() {
            layer.weight.fill(T::ZERO);
            layer.bias.fill(T::ZERO);
            for part in &ws.part_grads {
                let p = &part.layers[l];
                layer
                    .weight
                    .iter_mut()
                    .zip(&p.weight)
                    .for_each(|(a, &b)| *a += b);
                layer
                    .bias
                    .iter_mut()
                    .zip(&p.bias)
                    .for_each(|(a, &b)| *a += b);
            }
        }
        Ok(())
    }

    /// One backward pass over all of `ws`'s rows.
    fn backward_pass(
        &self,
        ws: &mut MlpWorkspace<T>,
        bar_k: &[f64],
        bar_c: &[f64],
        grads: &mut Mlp<T>,
        par: Par,
    ) -> Result<(), ModelError> {
        let rows = ws.rows;
        let shapes_match = self.same_shape(grads);
        if bar_k.len() != rows || bar_c.len() != rows || !shapes_match {
            return Err(ModelError::Encode {
                reason: format!(
                    "backward of {rows} rows given {} and {} upstream gradients or a \
                     gradient buffer of another shape",
                    bar_k.len(),
                    bar_c.len()
                ),
            });
        }
        let sigmoid = |o: T| 1.0 / (1.0 + (-o.wide()).exp());
        // dZ of the output layer: ḡ σ(o), column-major rows × 2.
        for i in 0..rows {
            ws.grad[i] = T::of(bar_k[i] * sigmoid(ws.out[i]));
            ws.grad[rows + i] = T::of(bar_c[i] * sigmoid(ws.out[rows + i]));
        }
        for l in (0..self.layers.len()).rev() {
            let layer = &self.layers[l];
            let (fan_in, fan_out) = (layer.fan_in, layer.fan_out);
            let dz = &ws.grad[..rows * fan_out];
            let a = if l == 0 {
                &ws.input[..rows * fan_in]
            } else {
                &ws.hidden[l - 1][..rows * fan_in]
            };
            let g = &mut grads.layers[l];
            let dzm = MatRef::from_column_major_slice(dz, rows, fan_out);
            let am = MatRef::from_column_major_slice(a, rows, fan_in);
            let gw = MatMut::from_row_major_slice_mut(&mut g.weight, fan_in, fan_out);
            matmul(gw, Accum::Replace, am.transpose(), dzm, T::ONE, par);
            for (b, column) in g.bias.iter_mut().zip(dz.chunks_exact(rows)) {
                *b = sum(column);
            }
            if l == 0 {
                break;
            }
            // dA = dZ Wᵀ, then dZ of the layer below = dA ⊙ silu'(z).
            let da = &mut ws.grad_next[..rows * fan_in];
            let dam = MatMut::from_column_major_slice_mut(&mut *da, rows, fan_in);
            matmul(
                dam,
                Accum::Replace,
                dzm,
                layer.weight_ref().transpose(),
                T::ONE,
                par,
            );
            let h = &ws.hidden[l - 1][..rows * fan_in];
            let s = &ws.gate[l - 1][..rows * fan_in];
            elementwise_with(da, h, s, par, |d, h, s| *d *= s + h * (T::ONE - s));
            std::mem::swap(&mut ws.grad, &mut ws.grad_next);
        }
        Ok(())
    }
}

/// `f` on each pair of `a` and `b` (equal lengths), in parallel chunks unless `par` is
/// sequential, on the widest vector unit the CPU has ([`widest_simd`]).
fn elementwise<T: Real>(a: &mut [T], b: &mut [T], par: Par, f: impl Fn(&mut T, &mut T) + Sync) {
    let run = |(a, b): (&mut [T], &mut [T])| {
        widest_simd(
            #[inline(always)]
            || a.iter_mut().zip(b).for_each(|(x, y)| f(x, y)),
        );
    };
    match par {
        Par::Seq => run((a, b)),
        _ => a
            .par_chunks_mut(CHUNK)
            .zip(b.par_chunks_mut(CHUNK))
            .for_each(run),
    }
}

/// `f(a_i, b_i, c_i)` updating `a` in place, in parallel chunks unless `par` is
/// sequential, on the widest vector unit the CPU has ([`widest_simd`]).
fn elementwise_with<T: Real>(
    a: &mut [T],
    b: &[T],
    c: &[T],
    par: Par,
    f: impl Fn(&mut T, T, T) + Sync,
) {
    let run = |(a, (b, c)): (&mut [T], (&[T], &[T]))| {
        widest_simd(
            #[inline(always)]
            || {
                for ((x, &y), &z) in a.iter_mut().zip(b).zip(c) {
                    f(x, y, z);
                }
            },
        );
    };
    match par {
        Par::Seq => run((a, (b, c))),
        _ => a
            .par_chunks_mut(CHUNK)
            .zip(b.par_chunks(CHUNK).zip(c.par_chunks(CHUNK)))
            .for_each(run),
    }
}

/// The sum of `x` in sixteen interleaved partial sums, which vectorise (one running sum
/// is a chain of dependent additions).
fn sum<T: Real>(x: &[T]) -> T {
    widest_simd(
        #[inline(always)]
        || {
            let mut acc = [T::ZERO; 16];
            let chunks = x.chunks_exact(16);
            let tail = chunks.remainder().iter().fold(T::ZERO, |s, &v| s + v);
            for c in chunks {
                for k in 0..16 {
                    acc[k] += c[k];
                }
            }
            acc.iter().fold(tail, |s, &v| s + v)
        },
    )
}

/// Runs `f` compiled for the widest vector instructions this CPU has (AVX-512, else
/// AVX2, else the baseline SSE2 the build targets): the element-wise loops of the
/// passes (the SiLU with its polynomial `exp`) then run 16 or 8 lanes wide instead of
/// 4. The loops use no fused multiply-add and the same operations in the same order at
/// every width, so the results are the same bits on every CPU.
#[inline(always)]
fn widest_simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, checked on the line above.
            return unsafe { simd_avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked on the line above.
            return unsafe { simd_avx2(f) };
        }
    }
    f()
}

/// `f()` compiled with AVX-512F enabled (`f` is inlined here).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn simd_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// `f()` compiled with AVX2 enabled (`f` is inlined here).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn simd_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// The buffers of one forward and backward pass, grown to the largest row count seen.
#[derive(Debug, Clone)]
pub struct MlpWorkspace<T> {
    rows: usize,
    /// Standardised input, column-major `rows × inputs`.
    input: Vec<T>,
    /// Per hidden layer, `h = silu(z)`.
    hidden: Vec<Vec<T>>,
    /// Per hidden layer, `σ(z)`.
    gate: Vec<Vec<T>>,
    /// Output pre-activations, column-major `rows × 2`.
    out: Vec<T>,
    /// Back-propagated gradients (two, swapped between layers).
    grad: Vec<T>,
    grad_next: Vec<T>,
    k: Vec<f64>,
    c: Vec<f64>,
    /// The row ranges of the last blocked forward pass (empty: it ran in one piece).
    blocks: Vec<(usize, usize)>,
    /// The workspaces of those blocks.
    parts: Vec<MlpWorkspace<T>>,
    /// The blocks' weight gradients, summed into the caller's.
    part_grads: Vec<Mlp<T>>,
}

impl<T: Real> MlpWorkspace<T> {
    /// An empty workspace; the first pass sizes it.
    pub fn new() -> Self {
        Self {
            rows: 0,
            input: Vec::new(),
            hidden: Vec::new(),
            gate: Vec::new(),
            out: Vec::new(),
            grad: Vec::new(),
            grad_next: Vec::new(),
            k: Vec::new(),
            c: Vec::new(),
            blocks: Vec::new(),
            parts: Vec::new(),
            part_grads: Vec::new(),
        }
    }

    /// `k` of the last forward pass.
    pub fn k(&self) -> &[f64] {
        &self.k[..self.rows]
    }

    /// `c` of the last forward pass.
    pub fn c(&self) -> &[f64] {
        &self.c[..self.rows]
    }

    fn reserve(&mut self, mlp: &Mlp<T>, rows: usize) {
        let grow = |v: &mut Vec<T>, len: usize| {
            if v.len() < len {
                v.resize(len, T::ZERO);
            }
        };
        let hidden = &mlp.layers[..mlp.layers.len() - 1];
        self.hidden.resize_with(hidden.len(), Vec::new);
        self.gate.resize_with(hidden.len(), Vec::new);
        for ((h, s), layer) in self.hidden.iter_mut().zip(&mut self.gate).zip(hidden) {
            grow(h, rows * layer.fan_out);
            grow(s, rows * layer.fan_out);
        }
        let widest = mlp.layers.iter().map(|l| l.fan_out).max().unwrap_or(2);
        grow(&mut self.input, rows * mlp.inputs());
        grow(&mut self.out, rows * 2);
        grow(&mut self.grad, rows * widest);
        grow(&mut self.grad_next, rows * widest);
        if self.k.len() < rows {
            self.k.resize(rows, 0.0);
            self.c.resize(rows, 0.0);
        }
    }
}

impl<T: Real> Default for MlpWorkspace<T> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_mlp(widths: &[usize], seed: u64) -> Mlp<f64> {
        let mut state = seed;
        let mut next = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        let layers = widths
            .windows(2)
            .map(|w| Layer {
                fan_in: w[0],
                fan_out: w[1],
                weight: (0..w[0] * w[1]).map(|_| next() * 0.9).collect(),
                bias: (0..w[1]).map(|_| next() * 0.5).collect(),
            })
            .collect();
        Mlp::new(layers).expect("mlp")
    }

    fn loss(mlp: &Mlp<f64>, norm: &Normalisation, data: &[f64], rows: usize) -> f64 {
        let mut ws = MlpWorkspace::new();
        mlp.forward(norm, data, rows, &mut ws, Par::Seq)
            .expect("forward");
        // A loss with distinct upstream weights per node and head.
        (0..rows)
            .map(|i| (1.0 + 0.1 * i as f64) * ws.k()[i] - (0.5 + 0.03 * i as f64) * ws.c()[i])
            .sum()
    }

    #[test]
    fn hand_backward_matches_finite_differences_on_every_parameter_tensor() {
        let widths = [3, 6, 5, 2];
        let mlp = random_mlp(&widths, 3);
        let norm = Normalisation {
            mean: vec![0.2, -0.1, 1.0],
            std: vec![1.5, 0.7, 2.0],
        };
        let rows = 7;
        let data: Vec<f64> = (0..rows * 3)
            .map(|i| (i as f64 * 0.77).sin() * 2.0)
            .collect();
        let bar_k: Vec<f64> = (0..rows).map(|i| 1.0 + 0.1 * i as f64).collect();
        let bar_c: Vec<f64> = (0..rows).map(|i| -(0.5 + 0.03 * i as f64)).collect();
        let mut ws = MlpWorkspace::new();
        mlp.forward(&norm, &data, rows, &mut ws, Par::Seq)
            .expect("forward");
        let mut grads = mlp.zeros_like();
        mlp.backward(&mut ws, &bar_k, &bar_c, &mut grads, Par::Seq)
            .expect("backward");
        for l in 0..mlp.layers().len() {
            for bias in [false, true] {
                let len = if bias {
                    mlp.layers()[l].bias.len()
                } else {
                    mlp.layers()[l].weight.len()
                };
                for i in 0..len {
                    let shifted = |h: f64| {
                        let mut m = mlp.clone();
                        let layer = &mut m.layers[l];
                        let p = if bias {
                            &mut layer.bias[i]
                        } else {
                            &mut layer.weight[i]
                        };
                        *p += h;
                        loss(&m, &norm, &data, rows)
                    };
                    let h = 1e-6;
                    let fd = (shifted(h) - shifted(-h)) / (2.0 * h);
                    let g = &grads.layers[l];
                    let an = if bias { g.bias[i] } else { g.weight[i] };
                    assert!(
                        (fd - an).abs() <= 1e-7 * (1.0 + fd.abs()),
                        "layer {l} {} [{i}]: backward {an} vs finite difference {fd}",
                        if bias { "bias" } else { "weight" }
                    );
                }
            }
        }
    }

    #[test]
    fn parallel_and_sequential_passes_agree_and_a_reused_workspace_forgets_larger_batches() {
        let mlp = random_mlp(&[4, 16, 16, 2], 9);
        let norm = Normalisation::identity(4);
        let data: Vec<f64> = (0..4 * 40_000).map(|i| (i as f64 * 0.013).cos()).collect();
        let mut big = MlpWorkspace::new();
        mlp.forward(&norm, &data, 40_000, &mut big, Par::rayon(0))
            .expect("big");
        let mut small = MlpWorkspace::new();
        mlp.forward(&norm, &data[..4 * 100], 100, &mut small, Par::Seq)
            .expect("small");
        // The big workspace reused for a small batch gives what a fresh one gives.
        mlp.forward(&norm, &data[..4 * 100], 100, &mut big, Par::rayon(0))
            .expect("reuse");
        assert_eq!(big.k(), small.k());
        assert_eq!(big.c(), small.c());
        let bar: Vec<f64> = (0..100).map(|i| i as f64 * 0.01).collect();
        let (mut ga, mut gb) = (mlp.zeros_like(), mlp.zeros_like());
        mlp.backward(&mut big, &bar, &bar, &mut ga, Par::rayon(0))
            .expect("a");
        mlp.backward(&mut small, &bar, &bar, &mut gb, Par::Seq)
            .expect("b");
        for (a, b) in ga.layers().iter().zip(gb.layers()) {
            for (x, y) in a
                .weight
                .iter()
                .chain(&a.bias)
                .zip(b.weight.iter().chain(&b.bias))
            {
                assert!((x - y).abs() <= 1e-12 * (1.0 + y.abs()), "{x} vs {y}");
            }
        }
    }

    #[test]
    fn the_wide_vector_loops_give_the_same_bits_as_the_baseline_ones() {
        let xs: Vec<f32> = (0..10_007)
            .map(|i| ((i * 7919) % 2003) as f32 / 100.0 - 10.0)
            .collect();
        let silu = |h: &mut f32, s: &mut f32| {
            let sig = 1.0 / (1.0 + (-*h).exp());
            *s = sig;
            *h *= sig;
        };
        let (mut wide, mut wide_gate) = (xs.clone(), vec![0.0_f32; xs.len()]);
        elementwise(&mut wide, &mut wide_gate, Par::Seq, silu);
        let (mut base, mut base_gate) = (xs.clone(), vec![0.0_f32; xs.len()]);
        // The baseline build's loop, outside `widest_simd`.
        base.iter_mut()
            .zip(&mut base_gate)
            .for_each(|(h, s)| silu(h, s));
        assert!(wide
            .iter()
            .zip(&base)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        assert!(wide_gate
            .iter()
            .zip(&base_gate)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        let exact: f64 = xs.iter().map(|&x| f64::from(x)).sum();
        assert!((f64::from(sum(&xs)) - exact).abs() < 1e-3 * exact.abs().max(1.0));
    }

    #[test]
    fn row_blocked_passes_agree_with_one_pass() {
        let mlp = random_mlp(&[4, 16, 16, 2], 5);
        let norm = Normalisation::identity(4);
        let rows = 3 * BLOCK_ROWS + 17;
        assert!(row_blocks(rows, Par::rayon(2)).len() > 1);
        let data: Vec<f64> = (0..4 * rows).map(|i| (i as f64 * 0.007).sin()).collect();
        let bar_k: Vec<f64> = (0..rows).map(|i| (i as f64 * 0.01).cos()).collect();
        let bar_c: Vec<f64> = (0..rows).map(|i| (i as f64 * 0.02).sin()).collect();
        let (mut blocked, mut whole) = (MlpWorkspace::new(), MlpWorkspace::new());
        let (mut ga, mut gb) = (mlp.zeros_like(), mlp.zeros_like());
        // Twice, so a reused blocked workspace is checked too.
        for _ in 0..2 {
            mlp.forward(&norm, &data, rows, &mut blocked, Par::rayon(2))
                .expect("blocked");
            mlp.forward(&norm, &data, rows, &mut whole, Par::Seq)
                .expect("whole");
            assert_eq!(blocked.k(), whole.k());
            assert_eq!(blocked.c(), whole.c());
            mlp.backward(&mut blocked, &bar_k, &bar_c, &mut ga, Par::rayon(2))
                .expect("a");
            mlp.backward(&mut whole, &bar_k, &bar_c, &mut gb, Par::Seq)
                .expect("b");
            for (a, b) in ga.parameters().zip(gb.parameters()) {
                for (x, y) in a.iter().zip(b) {
                    assert!((x - y).abs() <= 1e-10 * (1.0 + y.abs()), "{x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn f32_exp_is_accurate_to_rounding_and_saturates_without_overflow() {
        let mut worst = 0.0f64;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4;
            let want = f64::from(x).exp();
            let got = f64::from(Real::exp(x));
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 4e-7, "worst relative error {worst:e}");
        for x in [-1e30f32, -200.0, -88.0, 89.0, 500.0, f32::MAX] {
            let v = Real::exp(x);
            assert!(v.is_finite() && v > 0.0, "exp({x}) = {v}");
        }
        assert!(Real::exp(-1000.0f32) < 1e-37 && Real::exp(1000.0f32) > 1e38);
    }

    #[test]
    fn misshapen_inputs_and_gradients_are_refused() {
        let mlp = random_mlp(&[3, 4, 2], 1);
        let mut ws = MlpWorkspace::new();
        let norm = Normalisation::identity(3);
        assert!(mlp.forward(&norm, &[0.0; 5], 2, &mut ws, Par::Seq).is_err());
        mlp.forward(&norm, &[0.0; 6], 2, &mut ws, Par::Seq)
            .expect("ok");
        let mut grads = mlp.zeros_like();
        assert!(mlp
            .backward(&mut ws, &[1.0], &[1.0, 2.0], &mut grads, Par::Seq)
            .is_err());
        let mut wrong = random_mlp(&[3, 5, 2], 1);
        assert!(mlp
            .backward(&mut ws, &[1.0; 2], &[1.0; 2], &mut wrong, Par::Seq)
            .is_err());
        assert!(Mlp::new(vec![Layer {
            fan_in: 2,
            fan_out: 3,
            weight: vec![0.0; 6],
            bias: vec![0.0; 3],
        }])
        .is_err());
    }
}
