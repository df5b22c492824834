//! Refactor + solve of A(k, c) on a planned field's mesh with each factorization kind
//! (fastest of seven): `cargo run -p groundstation-core --example factor_probe -- FIELD`.

use std::time::Instant;

use faer::Par;
use groundstation_core::factor::{FactorKind, FactorUse, MeshSystem};
use groundstation_core::fem::{Operators, Variant};
use groundstation_core::field::Field;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args().nth(1).ok_or("usage: factor_probe FIELD")?;
    let field = Field::load(std::path::Path::new(&path))?;
    let mesh = field.mesh();
    let ops = Operators::assemble(mesh);
    let mut values = vec![0.0; ops.system_pattern().nnz()];
    ops.fill_system(
        Variant::Diagonal,
        field.conductivity(),
        field.running_cost(),
        &mut values,
    )?;
    for kind in [FactorKind::Simplicial, FactorKind::Supernodal] {
        let t = Instant::now();
        let system = MeshSystem::from_operators(ops.clone(), kind)?;
        let symbolic_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let mut factor = system.factor_for(FactorUse::Refactors, &values, Par::Seq)?;
        let first_ms = t.elapsed().as_secs_f64() * 1e3;
        let (mut refactor_ms, mut solve_ms) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..7 {
            let t = Instant::now();
            factor.refactor(&values)?;
            refactor_ms = refactor_ms.min(t.elapsed().as_secs_f64() * 1e3);
            let mut x = ops.mass0_lumped.clone();
            let t = Instant::now();
            factor.solve_vec_in_place(&mut x);
            solve_ms = solve_ms.min(t.elapsed().as_secs_f64() * 1e3);
        }
        println!(
            "{kind:?}: symbolic {symbolic_ms:.1} ms, first Refactors factor {first_ms:.1} ms, \
             refactor {refactor_ms:.2} ms, solve {solve_ms:.2} ms"
        );
    }
    Ok(())
}
