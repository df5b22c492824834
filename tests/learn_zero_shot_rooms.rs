//! The shipped default model zero-shot on the rooms no model was trained on: the paper's
//! case1 and case2 and the four evaluation rooms (forest, u-trap, door, slalom), each
//! meshed at its own default edge and scored against its exact geodesic. This guards the
//! whole learned pipeline (mesher, features, network, solve) of the model `plan` and
//! `fly` use: each room must stay within the relative-L2 target of 8 %, and well
//! below the unlearned PDE.

use groundstation::features::FeatureOptions;
use groundstation::fem::Variant;
use groundstation::learn::evaluate_scenes;
use groundstation::model::UnlearnedPde;
use groundstation::plan::shipped_model;
use groundstation::scene::Scene;

const ROOMS: [&str; 6] = ["case1", "case2", "forest", "u-trap", "door", "slalom"];

#[test]
fn the_default_model_stays_within_eight_percent_on_every_unseen_room() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
    let scenes: Vec<Scene> = ROOMS
        .iter()
        .map(|n| Scene::load(&dir.join(format!("{n}.toml"))).expect("shipped scene"))
        .collect();
    let model = shipped_model().expect("shipped model");
    let features = FeatureOptions::default();
    let variant = model.metadata().variant;
    let learned = evaluate_scenes(&model, &scenes, None, variant, &features).expect("scores");
    let unlearned = evaluate_scenes(
        &UnlearnedPde::default(),
        &scenes,
        None,
        Variant::Diagonal,
        &features,
    )
    .expect("scores");
    assert!(learned.failed.is_empty(), "{:?}", learned.failed);
    for (l, u) in learned.samples.iter().zip(&unlearned.samples) {
        println!(
            "{:8} L2 {:5.2} % (unlearned {:5.2} %)  cosine {:.4} (unlearned {:.4})",
            l.label, l.relative_l2_pct, u.relative_l2_pct, l.policy_cosine, u.policy_cosine
        );
        assert!(
            l.relative_l2_pct <= 8.0,
            "{}: {:.2} %",
            l.label,
            l.relative_l2_pct
        );
        assert!(
            l.relative_l2_pct * 6.0 < u.relative_l2_pct,
            "{}: {:.2} % is not 6x below the unlearned {:.2} %",
            l.label,
            l.relative_l2_pct,
            u.relative_l2_pct
        );
        assert!(
            l.policy_cosine < u.policy_cosine,
            "{}: cosine {:.4} not below the unlearned {:.4}",
            l.label,
            l.policy_cosine,
            u.policy_cosine
        );
    }
}

#[test]
fn lowering_the_temperature_brings_the_unlearned_pde_to_the_geodesic_on_every_unseen_room() {
    // V = −ε ln z with k = c = 1 tends to the geodesic distance as ε → 0 (the wall and
    // cut-locus layers are about ε wide), so both errors fall with ε in every room.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
    let scenes: Vec<Scene> = ROOMS
        .iter()
        .map(|n| Scene::load(&dir.join(format!("{n}.toml"))).expect("shipped scene"))
        .collect();
    let features = FeatureOptions::default();
    let reports: Vec<_> = [1.0, 0.25, 0.05]
        .iter()
        .map(|&t| {
            let model = UnlearnedPde::at_temperature(t);
            let report = evaluate_scenes(&model, &scenes, None, Variant::Diagonal, &features)
                .expect("scores");
            assert!(report.failed.is_empty(), "ε {t}: {:?}", report.failed);
            (t, report)
        })
        .collect();
    for room in 0..ROOMS.len() {
        let scores: Vec<_> = reports.iter().map(|(t, r)| (t, &r.samples[room])).collect();
        for pair in scores.windows(2) {
            let ((ta, a), (tb, b)) = (pair[0], pair[1]);
            println!(
                "{:8} ε {ta} → {tb}: L2 {:5.2} → {:5.2} %, cosine {:.4} → {:.4}",
                a.label, a.relative_l2_pct, b.relative_l2_pct, a.policy_cosine, b.policy_cosine
            );
            assert!(
                b.relative_l2_pct < a.relative_l2_pct,
                "{}: L2 rose",
                a.label
            );
            assert!(
                b.policy_cosine < a.policy_cosine,
                "{}: cosine rose",
                a.label
            );
        }
        let (_, coldest) = scores[scores.len() - 1];
        assert!(
            coldest.relative_l2_pct <= 5.0 && coldest.policy_cosine <= 0.03,
            "{} at ε 0.05: L2 {:.2} %, cosine {:.4}",
            coldest.label,
            coldest.relative_l2_pct,
            coldest.policy_cosine
        );
    }
}
