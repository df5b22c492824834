//! The training gradient, taken by one adjoint solve and the network's autograd, must be
//! the derivative of the loss that the forward pass computes: compared here against
//! central finite differences of that loss with respect to individual network weights
//! (first, middle and output layers, and both head biases), on a small mesh with
//! spatially varying coefficients, for both operator variants. A sign or factor slip
//! anywhere along features → Q_θ → (k, c) → A z = b → V = −ln z → loss shows up here.

use candle_core::{DType, Device, Tensor};
use geo::{Coord, LineString, MultiPolygon, Polygon};
use groundstation::fem::Variant;
use groundstation::learn::{batch_loss_and_gradients, CoefficientNet, Normalisation, Sample};
use groundstation::mesh::{generate, MeshOptions};
use groundstation::scene::Goal;

/// A 1.2 m × 0.8 m room with a square pillar, meshed coarsely (about 100 nodes).
fn room() -> groundstation::mesh::Mesh {
    let ring = |pts: &[[f64; 2]]| {
        LineString::new(pts.iter().map(|p| Coord { x: p[0], y: p[1] }).collect())
    };
    let outer = ring(&[[0.0, 0.0], [1.2, 0.0], [1.2, 0.8], [0.0, 0.8]]);
    let hole = ring(&[[0.5, 0.3], [0.5, 0.5], [0.7, 0.5], [0.7, 0.3]]);
    let space = MultiPolygon(vec![Polygon::new(outer, vec![hole])]);
    generate(
        &space,
        &MeshOptions {
            max_edge_m: 0.12,
            ..MeshOptions::default()
        },
    )
    .expect("mesh")
}

/// A sample whose "features" are smooth functions of position (any inputs will do for
/// a gradient check) and whose target is the Euclidean distance to the goal.
fn sample(goal: [f64; 2]) -> Sample {
    let mesh = room();
    let names: Vec<String> = ["x", "y", "xy", "wave"].map(String::from).to_vec();
    let features = mesh
        .nodes
        .iter()
        .flat_map(|p| [p[0], p[1], p[0] * p[1], (3.0 * p[0]).sin() * p[1]])
        .collect();
    let target = mesh
        .nodes
        .iter()
        .map(|p| ((p[0] - goal[0]).hypot(p[1] - goal[1]) - 0.1).max(0.0))
        .collect();
    Sample {
        geometry: 0,
        label: "room".into(),
        mesh,
        goal: Goal {
            position: goal,
            radius_m: 0.1,
        },
        feature_names: names,
        features,
        target,
    }
}

fn set_entry(var: &candle_core::Var, index: usize, value: f64) {
    let dims = var.as_tensor().dims().to_vec();
    let mut values = var
        .as_tensor()
        .flatten_all()
        .and_then(|t| t.to_vec1::<f64>())
        .expect("values");
    values[index] = value;
    var.set(&Tensor::from_vec(values, dims, &Device::Cpu).expect("tensor"))
        .expect("set");
}

fn entry(var: &candle_core::Var, index: usize) -> f64 {
    var.as_tensor()
        .flatten_all()
        .and_then(|t| t.to_vec1::<f64>())
        .expect("values")[index]
}

#[test]
fn adjoint_gradient_matches_finite_differences_for_both_variants() {
    let samples = [sample([1.05, 0.65]), sample([0.15, 0.2])];
    let norm = Normalisation::measure(4, samples.iter().map(|s| s.features.as_slice()));
    for variant in [Variant::Diagonal, Variant::Whitney] {
        let net = CoefficientNet::new(norm.clone(), 11, DType::F64).expect("net");
        let vars = net.vars();
        // Scale the output layer up so that k and c vary by a factor of a few over the
        // room: the check then exercises spatially varying coefficients.
        let last = &vars[vars.len() - 2];
        let scaled = last.as_tensor().affine(400.0, 0.0).expect("scale");
        last.set(&scaled).expect("set");
        let (k, c) = net
            .coefficients(&samples[0].features, samples[0].rows())
            .expect("forward");
        let spread = |v: &[f64]| {
            v.iter().cloned().fold(f64::MIN, f64::max) / v.iter().cloned().fold(f64::MAX, f64::min)
        };
        let (sk, sc) = (spread(&k), spread(&c));
        assert!(
            sk > 1.3 && sc > 1.3,
            "coefficients too uniform: max/min k {sk}, c {sc}"
        );

        let (loss, grads) = batch_loss_and_gradients(&net, &samples, variant).expect("grad");
        assert!(loss > 1e-3, "{variant:?}: loss {loss} too small to test");
        let picks = [
            (0, 3),
            (0, 17),
            (3, 5),
            (4, 100),
            (8, 10),
            (8, 77),
            (9, 0),
            (9, 1),
        ];
        for (v, i) in picks {
            let var = &vars[v];
            let x = entry(var, i);
            let h = 1e-5 * (1.0 + x.abs());
            set_entry(var, i, x + h);
            let plus = batch_loss_and_gradients(&net, &samples, variant)
                .expect("+")
                .0;
            set_entry(var, i, x - h);
            let minus = batch_loss_and_gradients(&net, &samples, variant)
                .expect("-")
                .0;
            set_entry(var, i, x);
            let fd = (plus - minus) / (2.0 * h);
            let an = grads[v][i];
            assert!(
                (fd - an).abs() <= 1e-5 * fd.abs().max(an.abs()) + 1e-10,
                "{variant:?} var {v}[{i}]: adjoint {an:e} vs finite difference {fd:e}"
            );
            assert!(
                an.abs() > 1e-8,
                "{variant:?} var {v}[{i}]: gradient {an:e} vanishes"
            );
        }
    }
}
