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
    let total: f64 = weight.iter().sum();
    let norm: f64 = weight.iter().zip(target).map(|(w, t)| w * t * t).sum();
    if total <= 0.0 || norm <= 0.0 {
        return Err(LearnError::DegenerateSample(
            "no trusted node with a nonzero target".into(),
        ));
    }
    let mean = weight
        .iter()
        .zip(&residual)
        .map(|(w, r)| w * r)
        .sum::<f64>()
        / total;
    let loss = weight
        .iter()
        .zip(&residual)
        .map(|(w, r)| w * (r - mean).powi(2))
        .sum::<f64>()
        / norm;
    let dz = (0..n)
        .map(|i| {
            if weight[i] > 0.0 {
                -2.0 * temperature_m * weight[i] * (residual[i] - mean) / (norm * z[i])
            } else {
                0.0
            }
        })
        .collect();
    Ok((loss, dz))
}

/// The loss of `solution` (the last solve of `solver`) against `target`, and its
/// gradient with respect to the coefficients of that solve, by one adjoint solve.
pub fn sample_gradient(
    solver: &Solver,
    solution: &Solution,
    target: &[f64],
) -> Result<SampleGradient, LearnError> {
    let mass = &solver.operators().mass0_lumped;
    let (loss, dz) = value_loss(
        mass,
        &solution.z,
        &solution.trusted,
        target,
        solver.temperature_m(),
    )?;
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
}
