//! The VQ-VAE tokenizer on a collected point-maze dataset: landmarks are connected zones of
//! free space, training is deterministic by seed, and checkpoints round-trip.

use learner::quantizer::{
    dataset_tokens, token_pieces, LandmarkMap, Landmarks, Tokenizer, TrainedTokenizer, VqConfig, VqTokenizer,
};
use sim_workers::collect::{collect, CollectConfig, Style};
use sim_workers::EnvSpec;

/// Shares of the used tokens that cover exactly one connected piece of free space.
fn connected_share(spec: &EnvSpec, tok: &dyn Tokenizer) -> f64 {
    let pieces = token_pieces(&spec.maze, tok, 0.25);
    let used: Vec<usize> = pieces.into_iter().filter(|&p| p > 0).collect();
    used.iter().filter(|&&p| p == 1).count() as f64 / used.len() as f64
}

#[test]
fn vq_landmarks_are_connected_zones() {
    let spec = EnvSpec::parse("pointmaze-umaze", None, None).unwrap();
    let data = collect(
        &spec,
        &CollectConfig { style: Style::Diverse, episodes: 40, steps: 500, noise: 0.2, seed: 3 },
        2,
        &|_, _| {},
    )
    .unwrap();
    let config = VqConfig { codes: 16, steps: 1500, ..Default::default() };
    let mut last = None;
    let tok = VqTokenizer::train(&data, &config, 7, 100, |p| last = Some(*p)).unwrap();
    let last = last.unwrap();
    assert!(last.codes_used >= 8, "most codes in use: {last:?}");
    let share = connected_share(&spec, &tok);
    eprintln!("connected share {share}, {last:?}");
    assert!(share >= 0.9, "{:.0}% of landmarks are one connected zone", 100.0 * share);
    let tokens = dataset_tokens(&data, &tok);
    let map = LandmarkMap::new(&data, &tokens, tok.tokens());
    assert!(map.used() >= 8);
    // Deterministic by seed.
    let again = VqTokenizer::train(&data, &config, 7, 0, |_| {}).unwrap();
    assert_eq!(dataset_tokens(&data, &again), tokens);
    // The checkpoint (with its landmark map) round-trips; a truncated one is refused.
    let l = Landmarks { tokenizer: TrainedTokenizer::Vq(tok), map };
    let bytes = l.to_bytes();
    let back = Landmarks::from_bytes(&bytes).unwrap();
    assert_eq!(dataset_tokens(&data, &back.tokenizer), tokens);
    assert_eq!(back.map, l.map);
    let err = Landmarks::from_bytes(&bytes[..bytes.len() - 7]).unwrap_err().to_string();
    assert!(err.contains("truncated"), "{err}");
}
