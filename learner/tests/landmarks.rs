//! Landmark sequences of a real (small) point-maze dataset: a uniform grid tokenizer over the
//! dataset's extent, collapsed sequences whose consecutive landmarks are neighbouring cells,
//! and stitching that makes new sequences from shared landmarks.

use learner::landmarks::dataset_sequences;
use learner::quantizer::{GridTokenizer, Tokenizer};
use learner::sequences::{collapse, landmark_targets, stitch, StitchConfig};
use sim_workers::collect::{collect, CollectConfig, Style};
use sim_workers::EnvSpec;

#[test]
fn grid_sequences_of_a_collected_dataset_are_walkable_and_stitch() {
    let spec = EnvSpec::parse("pointmaze-medium", None, None).unwrap();
    let cfg =
        CollectConfig { style: Style::Diverse, episodes: 12, steps: 301, noise: 0.2, seed: 4, corner_visits: 0.0 };
    let data = collect(&spec, &cfg, 1, &|_, _| {}).unwrap();
    let grid = GridTokenizer::for_dataset(&data, 48).unwrap();
    assert!((40..=56).contains(&grid.tokens()), "{} tokens", grid.tokens());
    let seqs = dataset_sequences(&data, &grid);
    assert_eq!(seqs.len(), 12);
    for s in &seqs {
        assert_eq!(&collapse(s), s);
        assert!(s.len() >= 2, "an episode of 301 steps crosses cells: {s:?}");
        for w in s.windows(2) {
            let (a, b) = (w[0] as usize, w[1] as usize);
            let (ax, ay, bx, by) = (a % grid.nx, a / grid.nx, b % grid.nx, b / grid.nx);
            assert!(ax.abs_diff(bx) <= 1 && ay.abs_diff(by) <= 1, "landmark {a} -> {b} jumps cells");
        }
    }
    // Per-step targets of the first episode walk its sequence in order.
    let range = data.episodes()[0].clone();
    let tokens: Vec<u32> =
        range.map(|r| grid.token([data.observation(r)[0] as f64, data.observation(r)[1] as f64])).collect();
    let targets: Vec<u32> = collapse(&landmark_targets(&tokens).into_iter().flatten().collect::<Vec<_>>());
    assert_eq!(targets, seqs[0][1..].to_vec());

    let (new, report) = stitch(&seqs, &StitchConfig { count: 40, tries: 50, seed: 0 });
    assert_eq!(report.before, 12);
    assert!(report.made >= 30, "{report:?}");
    assert_eq!(new.len(), report.made);
}
