//! The supervised loss of one sample and its gradient through the elliptic solve.
//!
//! Takes a factored [`Solver`] state (after [`Solver::solve`] with the network's
//! coefficients), the solution `z` and the target `V*`; hands on the loss and
//! `(∂L/∂k, ∂L/∂c)` at every node, which the training loop pulls back through the
//! network with the surrogate `Σ_i k_i ḡ_k,i + c_i ḡ_c,i` (ḡ held constant), whose
//! parameter gradient is exactly `Jᵀ ḡ`.
//!
//! The loss. The paper minimises `‖V_θ − V*‖²`. With the goal-forced problem the scale
//! of `z` is arbitrary (the source is normalised, but nothing ties `z` at the goal to
//! 1), so `V = −ln z` carries an additive constant that no coefficient should have to
//! learn. We therefore use the best-constant form, normalised by the target:
//!
//! ```text
//! r_i = V_i − V*_i,   w_i = m_i t_i,   r̄ = Σ w_i r_i / Σ w_i,
//! L   = Σ w_i (r_i − r̄)² / Σ w_i V*_i²
//! ```
//!
//! with `m` the lumped mass and `t_i ∈ {0, 1}` the solver's trust mask (nodes where
//! `z` is not resolved carry no loss and no gradient). `√L` is exactly the relative L2
//! error that `targets::relative_l2` reports with `Shift::BestConstant` on trusted
//! nodes, so the loss and the metric agree and samples of different size weigh alike.
//! Since `Σ w (r − r̄) = 0`, `∂L/∂r_i = 2 w_i (r_i − r̄) / Σ w V*²`; then
//! `∂L/∂z_i = −∂L/∂r_i / z_i`, `λ = A⁻¹ ∂L/∂z` by [`Solver::adjoint`] (A symmetric, the
//! same Cholesky factor) and `∂L/∂(k, c)` by [`Solver::coefficient_gradients`].
//!
//! Anchor. [`LossWeights::anchor`] = [`Anchor::Goal`] takes `r̄` instead as the mean of
//! `r` over the goal disk's trusted nodes (`r̄ = Σ a_i r_i`, `a_i = w_i χ_G(i) / Σ_G w`):
//! V is anchored at 0 on the goal, where V* is 0, and `√L` is the raw relative L2 that
//! the paper reports (`eval`'s raw column). `Σ w (r − r̄)` no longer vanishes, so
//! `∂L/∂r_i = 2 (w_i (r_i − r̄) − a_i Σ_j w_j (r_j − r̄)) / Σ w V*²`, which covers both.
//!
//! Direction. The L2 term never sees the policy's direction. [`LossWeights::h1`] adds the
//! relative H¹ seminorm of the same residual, with `S` the P1 stiffness matrix (so
//! `rᵀ S r = ∫ |∇(V − V*)|²`, blind to the constant):
//!
//! ```text
//! L += h1 · r̃ᵀ S r̃ / V*ᵀ S V*,   r̃_i = t_i (r_i − r̄),   ∂/∂r_i = 2 h1 t_i (S r̃)_i / V*ᵀ S V*
//! ```
//!
//! Untrusted nodes carry `r̃ = 0` and get no gradient, as in the L2 term. The number of
//! untrusted nodes is reported ([`SampleGradient::trusted_fraction`]), never hidden.

use crate::fem::sparse_matvec;
use crate::solve::{Solution, Solver};

use super::LearnError;

/// The loss of one sample and its gradient with respect to the nodal coefficients.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleGradient {
    /// `L` of the module docs (the squared relative L2 error, best constant removed).
    pub loss: f64,
    /// `∂L/∂k` per node.
    pub dk: Vec<f64>,
    /// `∂L/∂c` per node.
    pub dc: Vec<f64>,
    /// Fraction of the nodes the solver trusted.
    pub trusted_fraction: f64,
}

/// The weights of the loss's terms (module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    /// Weight of the relative H¹ seminorm term beside the L2 one; default 0 (the paper's
    /// loss).
    pub h1: f64,
    /// Which constant the residual is taken relative to; default the best one.
    #[serde(default)]
    pub anchor: Anchor,
}

impl LossWeights {
    /// The terms beyond the paper's loss, as a model file records them (`anchor=goal`,
    /// `h1=0.5`, space-separated; empty for the paper's loss).
    pub fn describe(&self) -> String {
        let mut terms = Vec::new();
        if self.anchor != Anchor::BestConstant {
            terms.push(format!("anchor={}", self.anchor));
        }
        if self.h1 != 0.0 {
            terms.push(format!("h1={}", self.h1));
        }
        terms.join(" ")
    }
}

/// The constant `r̄` removed from the residual `r = V − V*` before it is measured
/// (module docs).
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Anchor {
    /// The mass-weighted mean of `r` over the trusted nodes: the constant that minimises
    /// the error, so `L` is the shifted relative L2.
    #[default]
    BestConstant,
    /// The mass-weighted mean of `r` over the goal disk's trusted nodes, where V* = 0: V
    /// is anchored at the goal and `L` is the raw relative L2 the paper reports
    /// (`eval`'s raw measure).
    Goal,
}

impl crate::Choice for Anchor {
    const ALL: &'static [Self] = &[Self::BestConstant, Self::Goal];

    fn name(self) -> &'static str {
        match self {
            Self::BestConstant => "best-constant",
            Self::Goal => "goal",
        }
    }

    fn help(self) -> &'static str {
        match self {
            Self::BestConstant => "V compared after removing the best constant (shifted L2)",
            Self::Goal => "V anchored at 0 on the goal disk, as V* is (the paper's raw L2)",
        }
    }
}

impl std::fmt::Display for Anchor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::Choice::name(*self))
    }
}

/// The residual of `V = −ε ln z` against the target relative to its anchor, on the
/// nodes that carry loss (trusted, `z > 0`): what both terms of the loss are made of.
struct Residual {
    /// `w_i = m_i t_i`.
    weight: Vec<f64>,
    /// `r̃_i = t_i (r_i − r̄)`.
    centred: Vec<f64>,
    /// `a_i = ∂r̄/∂r_i`: `w_i / Σ w` for the best constant, `w_i χ_G(i) / Σ_G w` for
    /// the goal.
    anchor: Vec<f64>,
}

impl Residual {
    /// `goal`: the goal disk's nodes, to anchor there; `None` for the best constant.
    fn new(
        mass: &[f64],
        z: &[f64],
        trusted: &[bool],
        target: &[f64],
        temperature_m: f64,
        goal: Option<&[u32]>,
    ) -> Result<Self, LearnError> {
        let n = mass.len();
        for (what, len) in [
            ("z", z.len()),
            ("trusted", trusted.len()),
            ("target", target.len()),
        ] {
            if len != n {
                return Err(LearnError::Length {
                    what,
                    got: len,
                    expected: n,
                });
            }
        }
        let weight: Vec<f64> = (0..n)
            .map(|i| {
                if trusted[i] && z[i] > 0.0 {
                    mass[i]
                } else {
                    0.0
                }
            })
            .collect();
        let residual: Vec<f64> = (0..n)
            .map(|i| {
                if weight[i] > 0.0 {
                    -temperature_m * z[i].ln() - target[i]
                } else {
                    0.0
                }
            })
            .collect();
        let mut anchor = match goal {
            None => weight.clone(),
            Some(nodes) => {
                let mut a = vec![0.0; n];
                for &g in nodes {
                    let g = g as usize;
                    if g >= n {
                        return Err(LearnError::Length {
                            what: "goal node",
                            got: g,
                            expected: n,
                        });
                    }
                    a[g] = weight[g];
                }
                a
            }
        };
        let total: f64 = anchor.iter().sum();
        if total <= 0.0 {
            return Err(match goal {
                None => no_trusted_target(),
                Some(_) => LearnError::DegenerateSample(
                    "no trusted node in the goal disk to anchor V at".into(),
                ),
            });
        }
        anchor.iter_mut().for_each(|a| *a /= total);
        let mean = anchor
            .iter()
            .zip(&residual)
            .map(|(a, r)| a * r)
            .sum::<f64>();
        let centred = (0..n)
            .map(|i| {
                if weight[i] > 0.0 {
                    residual[i] - mean
                } else {
                    0.0
                }
            })
            .collect();
        Ok(Self {
            weight,
            centred,
            anchor,
        })
    }

    /// The L2 term and its `∂/∂z` (module docs).
    fn l2(
        &self,
        z: &[f64],
        target: &[f64],
        temperature_m: f64,
    ) -> Result<(f64, Vec<f64>), LearnError> {
        let norm: f64 = self.weight.iter().zip(target).map(|(w, t)| w * t * t).sum();
        if norm <= 0.0 {
            return Err(no_trusted_target());
        }
        let loss = self
            .weight
            .iter()
            .zip(&self.centred)
            .map(|(w, r)| w * r.powi(2))
            .sum::<f64>()
            / norm;
        // ∂L/∂V_i = 2 (w_i r̃_i − a_i Σ_j w_j r̃_j) / norm; the sum vanishes for the best
        // constant, not for the goal anchor.
        let weighted_sum: f64 = self
            .weight
            .iter()
            .zip(&self.centred)
            .map(|(w, r)| w * r)
            .sum();
        let dz = (0..z.len())
            .map(|i| {
                if self.weight[i] > 0.0 {
                    let dv = 2.0
                        * (self.weight[i] * self.centred[i] - self.anchor[i] * weighted_sum)
                        / norm;
                    -temperature_m * dv / z[i]
                } else {
                    0.0
                }
            })
            .collect();
        Ok((loss, dz))
    }

    /// The H¹ term (module docs) with weight `weight`, added to `loss` and `dz`.
    #[allow(clippy::too_many_arguments)] // the term's inputs and the two it adds to
    fn add_h1(
        &self,
        stiffness: &faer::sparse::SparseColMat<usize, f64>,
        z: &[f64],
        target: &[f64],
        temperature_m: f64,
        weight: f64,
        loss: &mut f64,
        dz: &mut [f64],
    ) -> Result<(), LearnError> {
        let n = z.len();
        let active = |i: usize| self.weight[i] > 0.0;
        let masked_target: Vec<f64> = (0..n)
            .map(|i| if active(i) { target[i] } else { 0.0 })
            .collect();
        let mut sr = vec![0.0; n];
        let mut st = vec![0.0; n];
        sparse_matvec(
            stiffness.symbolic(),
            stiffness.val(),
            &self.centred,
            &mut sr,
        );
        sparse_matvec(
            stiffness.symbolic(),
            stiffness.val(),
            &masked_target,
            &mut st,
        );
        let norm: f64 = masked_target.iter().zip(&st).map(|(a, b)| a * b).sum();
        if norm <= 0.0 {
            return Err(LearnError::DegenerateSample(
                "the target has no gradient on the trusted nodes".into(),
            ));
        }
        *loss += weight
            * self
                .centred
                .iter()
                .zip(&sr)
                .map(|(a, b)| a * b)
                .sum::<f64>()
            / norm;
        // r̃ depends on every V_j through r̄: ∂(r̃ᵀSr̃)/∂V_i = 2 t_i (S r̃)_i
        // − 2 a_i Σ_j t_j (S r̃)_j. S·1 = 0 makes the full sum of S r̃ vanish, but not
        // its sum over the trusted nodes when some are untrusted.
        let trusted_sum: f64 = (0..n).filter(|&i| active(i)).map(|i| sr[i]).sum();
        for i in 0..n {
            if active(i) {
                let dv = 2.0 * weight * (sr[i] - self.anchor[i] * trusted_sum) / norm;
                dz[i] += -temperature_m * dv / z[i];
            }
        }
        Ok(())
    }
}

fn no_trusted_target() -> LearnError {
    LearnError::DegenerateSample("no trusted node with a nonzero target".into())
}

/// `L` and `∂L/∂z` for a solution `z` with trust mask `trusted`, target `target` and
/// lumped mass `mass` (module docs), with `V = −ε ln z` at temperature `temperature_m`
/// (ε; 1 m is the paper's `V = −ln z`).
pub fn value_loss(
    mass: &[f64],
    z: &[f64],
    trusted: &[bool],
    target: &[f64],
    temperature_m: f64,
) -> Result<(f64, Vec<f64>), LearnError> {
    Residual::new(mass, z, trusted, target, temperature_m, None)?.l2(z, target, temperature_m)
}

/// The H¹ term of the module docs, added to `loss` and `dz` (as [`value_loss`] made them)
/// for the stiffness matrix `stiffness` and weight `weight`.
#[allow(clippy::too_many_arguments)] // the loss's inputs, as value_loss takes them
pub fn add_h1_term(
    stiffness: &faer::sparse::SparseColMat<usize, f64>,
    mass: &[f64],
    z: &[f64],
    trusted: &[bool],
    target: &[f64],
    temperature_m: f64,
    weight: f64,
    loss: &mut f64,
    dz: &mut [f64],
) -> Result<(), LearnError> {
    check_stiffness(stiffness, mass.len())?;
    Residual::new(mass, z, trusted, target, temperature_m, None)?.add_h1(
        stiffness,
        z,
        target,
        temperature_m,
        weight,
        loss,
        dz,
    )
}

fn check_stiffness(
    stiffness: &faer::sparse::SparseColMat<usize, f64>,
    n: usize,
) -> Result<(), LearnError> {
    if stiffness.nrows() == n && stiffness.ncols() == n {
        Ok(())
    } else {
        Err(LearnError::Length {
            what: "stiffness",
            got: stiffness.nrows(),
            expected: n,
        })
    }
}

/// The loss of `solution` (the last solve of `solver`) against `target`, and its
/// gradient with respect to the coefficients of that solve, by one adjoint solve.
pub fn sample_gradient(
    solver: &Solver,
    solution: &Solution,
    target: &[f64],
    weights: LossWeights,
) -> Result<SampleGradient, LearnError> {
    let operators = solver.operators();
    let mass = &operators.mass0_lumped;
    let temperature_m = solver.temperature_m();
    let goal = match weights.anchor {
        Anchor::BestConstant => None,
        Anchor::Goal => Some(solution.goal_nodes.as_slice()),
    };
    let residual = Residual::new(
        mass,
        &solution.z,
        &solution.trusted,
        target,
        temperature_m,
        goal,
    )?;
    let (mut loss, mut dz) = residual.l2(&solution.z, target, temperature_m)?;
    if weights.h1 > 0.0 {
        check_stiffness(&operators.stiffness, mass.len())?;
        residual.add_h1(
            &operators.stiffness,
            &solution.z,
            target,
            temperature_m,
            weights.h1,
            &mut loss,
            &mut dz,
        )?;
    }
    let lambda = solver.adjoint(&dz)?;
    let (dk, dc) = solver.coefficient_gradients(&solution.z, &lambda)?;
    let trusted = solution.trusted.iter().filter(|&&t| t).count();
    Ok(SampleGradient {
        loss,
        dk,
        dc,
        trusted_fraction: trusted as f64 / solution.trusted.len().max(1) as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loss_ignores_an_additive_constant_on_v() {
        let mass = [1.0, 2.0, 0.5, 1.5];
        let target = [0.0, 1.0, 2.0, 3.0];
        let z: Vec<f64> = target.iter().map(|t: &f64| (-1.1 * t).exp()).collect();
        let shifted: Vec<f64> = z.iter().map(|v| v * 7.5).collect();
        let trusted = [true; 4];
        let (a, _) = value_loss(&mass, &z, &trusted, &target, 1.0).expect("loss");
        let (b, _) = value_loss(&mass, &shifted, &trusted, &target, 1.0).expect("loss");
        assert!(a > 1e-3);
        assert!((a - b).abs() < 1e-12 * a);
    }

    #[test]
    fn loss_gradient_in_z_matches_finite_differences() {
        let mass = [1.0, 2.0, 0.5, 1.5, 0.7];
        let target = [0.0, 1.0, 2.0, 3.0, 1.5];
        let z = [0.9, 0.35, 0.2, 0.04, 0.3];
        let trusted = [true, true, false, true, true];
        // At the paper's temperature and at a lower one (V = −0.3 ln z).
        for t in [1.0, 0.3] {
            let (_, dz) = value_loss(&mass, &z, &trusted, &target, t).expect("loss");
            for i in 0..5 {
                let h = 1e-7 * z[i];
                let (mut p, mut m) = (z, z);
                p[i] += h;
                m[i] -= h;
                let fd = (value_loss(&mass, &p, &trusted, &target, t).expect("l").0
                    - value_loss(&mass, &m, &trusted, &target, t).expect("l").0)
                    / (2.0 * h);
                assert!(
                    (fd - dz[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "ε {t}, node {i}: {fd} vs {}",
                    dz[i]
                );
            }
        }
    }

    #[test]
    fn the_goal_anchored_loss_and_its_gradient_match_finite_differences() {
        let mass = [1.0, 2.0, 0.5, 1.5, 0.7, 0.9];
        let target = [0.0, 0.0, 1.0, 2.0, 3.0, 1.5];
        let z = [0.95, 0.8, 0.35, 0.2, 0.04, 0.3];
        let trusted = [true, true, true, false, true, true];
        let goal = [0u32, 1];
        let loss = |z: &[f64]| {
            Residual::new(&mass, z, &trusted, &target, 0.3, Some(&goal))
                .and_then(|r| r.l2(z, &target, 0.3))
                .expect("loss")
        };
        let (anchored, dz) = loss(&z);
        let (best, _) = value_loss(&mass, &z, &trusted, &target, 0.3).expect("loss");
        assert!(
            anchored > best * 1.01,
            "the best constant is the least error: {anchored} vs {best}"
        );
        // V anchored at the goal's mean, then measured raw.
        let v: Vec<f64> = z.iter().map(|z| -0.3 * z.ln()).collect();
        let goal_mean = (mass[0] * v[0] + mass[1] * v[1]) / (mass[0] + mass[1]);
        let (mut err, mut norm) = (0.0, 0.0);
        for i in (0..6).filter(|&i| trusted[i]) {
            err += mass[i] * (v[i] - goal_mean - target[i]).powi(2);
            norm += mass[i] * target[i].powi(2);
        }
        assert!(
            (anchored - err / norm).abs() < 1e-12,
            "{anchored} vs {}",
            err / norm
        );
        assert_eq!(dz[3], 0.0, "an untrusted node gets no gradient");
        for i in 0..6 {
            let h = 1e-7 * z[i];
            let (mut p, mut m) = (z, z);
            p[i] += h;
            m[i] -= h;
            let fd = (loss(&p).0 - loss(&m).0) / (2.0 * h);
            assert!(
                (fd - dz[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "node {i}: {fd} vs {}",
                dz[i]
            );
        }
        let none = [false, false, true, false, true, true];
        assert!(
            Residual::new(&mass, &z, &none, &target, 0.3, Some(&goal)).is_err(),
            "a goal with no trusted node cannot anchor V"
        );
    }

    #[test]
    fn the_h1_term_and_its_gradient_in_z_match_finite_differences() {
        // A 4×3 grid of a 3×2 rectangle, one node untrusted; V* = distance to a corner.
        let mut nodes = Vec::new();
        for j in 0..3 {
            for i in 0..4 {
                nodes.push([f64::from(i), f64::from(j)]);
            }
        }
        let mut triangles = Vec::new();
        for j in 0..2u32 {
            for i in 0..3u32 {
                let a = j * 4 + i;
                triangles.push([a, a + 1, a + 5]);
                triangles.push([a, a + 5, a + 4]);
            }
        }
        let mesh = crate::mesh::Mesh::from_triangles(nodes, triangles).expect("mesh");
        let ops = crate::fem::Operators::assemble(&mesh);
        let mass = ops.mass0_lumped.clone();
        let target: Vec<f64> = mesh.nodes.iter().map(|p| p[0].hypot(p[1])).collect();
        let z: Vec<f64> = target
            .iter()
            .enumerate()
            .map(|(i, t)| (-(1.2 * t + 0.1 * (i as f64).sin()) / 0.4).exp())
            .collect();
        let mut trusted = vec![true; z.len()];
        trusted[7] = false;
        let total = |z: &[f64]| {
            let (mut loss, mut dz) = value_loss(&mass, z, &trusted, &target, 0.4).expect("l2");
            add_h1_term(
                &ops.stiffness,
                &mass,
                z,
                &trusted,
                &target,
                0.4,
                0.7,
                &mut loss,
                &mut dz,
            )
            .expect("h1");
            (loss, dz)
        };
        let (l2, _) = value_loss(&mass, &z, &trusted, &target, 0.4).expect("l2");
        let (loss, dz) = total(&z);
        assert!(
            loss > l2 * 1.01,
            "the H¹ term adds to the loss: {loss} vs {l2}"
        );
        assert_eq!(dz[7], 0.0, "an untrusted node gets no gradient");
        for i in 0..z.len() {
            let h = 1e-6 * z[i];
            let (mut p, mut m) = (z.clone(), z.clone());
            p[i] += h;
            m[i] -= h;
            let fd = (total(&p).0 - total(&m).0) / (2.0 * h);
            assert!(
                (fd - dz[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "node {i}: {fd} vs {}",
                dz[i]
            );
        }
        // V = V* + constant: no H¹ error.
        let exact: Vec<f64> = target.iter().map(|t| (-(t + 2.0) / 0.4).exp()).collect();
        let (mut loss, mut dz) = (0.0, vec![0.0; z.len()]);
        add_h1_term(
            &ops.stiffness,
            &mass,
            &exact,
            &trusted,
            &target,
            0.4,
            1.0,
            &mut loss,
            &mut dz,
        )
        .expect("h1");
        assert!(loss < 1e-20, "{loss}");
    }
}
