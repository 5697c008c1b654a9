//! The VQ-VAE tokenizer on a collected point-maze dataset: landmarks are connected zones of
//! free space, training is deterministic by seed, and checkpoints round-trip.

use learner::landmarks::{dataset_tokens, LandmarkMap, Landmarks, TrainedTokenizer};
use learner::quantizer::{Tokenizer, VqConfig, VqTokenizer};
use sim_workers::collect::{collect, CollectConfig, Style};
use sim_workers::EnvSpec;

/// For each token, how many connected pieces of free space it covers: the maze's free space
/// sampled on a square lattice of `spacing` metres, lattice points joined to their four
/// neighbours when both are free and share a token. A landmark that is one walkable zone
/// counts 1; 0 means the token covers no free point.
fn token_pieces(maze: &sim_workers::maze::Maze, tokenizer: &dyn Tokenizer, spacing: f64) -> Vec<usize> {
    let (lo, hi) = maze.world_bounds();
    let nx = ((hi[0] - lo[0]) / spacing).floor() as usize;
    let ny = ((hi[1] - lo[1]) / spacing).floor() as usize;
    let point = |i: usize, j: usize| [lo[0] + (i as f64 + 0.5) * spacing, lo[1] + (j as f64 + 0.5) * spacing];
    let free: Vec<bool> = (0..ny)
        .flat_map(|j| (0..nx).map(move |i| (i, j)))
        .map(|(i, j)| maze.cell_of(point(i, j)).is_some_and(|c| maze.is_free(c)))
        .collect();
    let xy: Vec<[f64; 2]> = (0..ny).flat_map(|j| (0..nx).map(move |i| point(i, j))).collect();
    let mut tok = vec![0u32; xy.len()];
    tokenizer.tokens_of(&xy, &mut tok);
    let mut seen = vec![false; xy.len()];
    let mut pieces = vec![0usize; tokenizer.tokens()];
    for start in 0..xy.len() {
        if !free[start] || seen[start] {
            continue;
        }
        pieces[tok[start] as usize] += 1;
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(k) = stack.pop() {
            let (i, j) = (k % nx, k / nx);
            let mut near = Vec::with_capacity(4);
            if i > 0 {
                near.push(k - 1);
            }
            if i + 1 < nx {
                near.push(k + 1);
            }
            if j > 0 {
                near.push(k - nx);
            }
            if j + 1 < ny {
                near.push(k + nx);
            }
            for n in near {
                if free[n] && !seen[n] && tok[n] == tok[start] {
                    seen[n] = true;
                    stack.push(n);
                }
            }
        }
    }
    pieces
}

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
        &CollectConfig { style: Style::Diverse, episodes: 40, steps: 500, noise: 0.2, seed: 3, corner_visits: 0.0 },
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
