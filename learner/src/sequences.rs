//! Landmark-token sequences of dataset trajectories, as QPHIL's planner and landmark policy
//! see them: consecutive repeats collapsed, the landmark-policy target of each step (the
//! token of the first later state whose token differs), and stitching augmentation (the
//! prefix of one sequence joined to the suffix of another where both sit in the same
//! landmark). Tokens are `u32` landmark ids from any tokenizer.

use std::collections::HashMap;

use qphil_data::rng::Rng;

/// `tokens` with consecutive repeats collapsed: `[3, 3, 5, 5, 5, 3]` -> `[3, 5, 3]`.
pub fn collapse(tokens: &[u32]) -> Vec<u32> {
    let mut out: Vec<u32> = Vec::with_capacity(tokens.len() / 4 + 1);
    for &t in tokens {
        if out.last() != Some(&t) {
            out.push(t);
        }
    }
    out
}

/// For each step t of one trajectory, the landmark-policy target: the token of the first
/// later step whose token differs from step t's; `None` on the trajectory's last landmark
/// (no later landmark to walk to).
pub fn landmark_targets(tokens: &[u32]) -> Vec<Option<u32>> {
    let mut out = vec![None; tokens.len()];
    let mut next: Option<u32> = None;
    for t in (0..tokens.len()).rev() {
        if t + 1 < tokens.len() && tokens[t + 1] != tokens[t] {
            next = Some(tokens[t + 1]);
        }
        out[t] = next;
    }
    out
}

/// Settings of [`stitch`].
#[derive(Clone, Debug, PartialEq)]
pub struct StitchConfig {
    /// New sequences to make.
    pub count: usize,
    /// Attempts per new sequence before giving up on it (a random pair may share no token).
    pub tries: usize,
    pub seed: u64,
}

/// What [`stitch`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StitchReport {
    pub before: usize,
    pub made: usize,
    /// New sequences that could not be made within their tries.
    pub failed: usize,
}

/// Stitching augmentation: `config.count` new sequences, each the prefix of a random
/// sequence `a` up to a landmark it shares with another random sequence `b`, followed by
/// `b`'s suffix after that landmark (`a[..=i] ++ b[j + 1..]` with `a[i] == b[j]`, both
/// positions drawn uniformly among the shared ones). The inputs must be collapsed; so is
/// every output. Deterministic by seed.
pub fn stitch(sequences: &[Vec<u32>], config: &StitchConfig) -> (Vec<Vec<u32>>, StitchReport) {
    let mut rng = Rng::new(config.seed);
    let mut out = Vec::with_capacity(config.count);
    let mut report = StitchReport { before: sequences.len(), ..Default::default() };
    // Where each token occurs, per sequence.
    let positions: Vec<HashMap<u32, Vec<usize>>> = sequences
        .iter()
        .map(|s| {
            let mut m: HashMap<u32, Vec<usize>> = HashMap::new();
            for (i, &t) in s.iter().enumerate() {
                m.entry(t).or_default().push(i);
            }
            m
        })
        .collect();
    if sequences.len() < 2 {
        report.failed = config.count;
        return (out, report);
    }
    for _ in 0..config.count {
        let mut made = false;
        for _ in 0..config.tries.max(1) {
            let a = rng.below(sequences.len());
            let b = rng.below(sequences.len());
            if a == b {
                continue;
            }
            // Shared (i in a, j in b) pairs, in a fixed order so the draw is reproducible.
            let mut shared: Vec<(usize, usize)> = Vec::new();
            for (i, t) in sequences[a].iter().enumerate() {
                if let Some(js) = positions[b].get(t) {
                    shared.extend(js.iter().map(|&j| (i, j)));
                }
            }
            // A cut at b's last landmark would only give a prefix of a.
            shared.retain(|&(_, j)| j + 1 < sequences[b].len());
            if shared.is_empty() {
                continue;
            }
            let (i, j) = shared[rng.below(shared.len())];
            let mut s = sequences[a][..=i].to_vec();
            s.extend_from_slice(&sequences[b][j + 1..]);
            if s == sequences[b] {
                continue; // a and b agree up to the cut: nothing new
            }
            out.push(s);
            made = true;
            break;
        }
        if made {
            report.made += 1;
        } else {
            report.failed += 1;
        }
    }
    (out, report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeats_collapse() {
        assert_eq!(collapse(&[3, 3, 5, 5, 5, 3]), vec![3, 5, 3]);
        assert_eq!(collapse(&[]), Vec::<u32>::new());
        assert_eq!(collapse(&[7]), vec![7]);
    }

    #[test]
    fn targets_are_the_next_different_landmark() {
        let tokens = [1, 1, 2, 2, 2, 1, 4, 4];
        assert_eq!(landmark_targets(&tokens), vec![Some(2), Some(2), Some(1), Some(1), Some(1), Some(4), None, None]);
        assert_eq!(landmark_targets(&[5, 5]), vec![None, None]);
    }

    #[test]
    fn stitching_joins_at_a_shared_landmark() {
        // a: 1 2 3 4, b: 9 3 8 7 share landmark 3: a[..=2] ++ b[2..] = 1 2 3 8 7, or
        // b[..=1] ++ a[3..] = 9 3 4.
        let seqs = vec![vec![1, 2, 3, 4], vec![9, 3, 8, 7]];
        let (new, report) = stitch(&seqs, &StitchConfig { count: 6, tries: 20, seed: 1 });
        assert_eq!(report.before, 2);
        assert_eq!(report.made + report.failed, 6);
        assert!(report.made > 0);
        for s in &new {
            assert!(s == &vec![1, 2, 3, 8, 7] || s == &vec![9, 3, 4], "{s:?}");
            assert_eq!(collapse(s), *s, "stitched sequences stay collapsed");
        }
        // Same seed, same sequences.
        assert_eq!(stitch(&seqs, &StitchConfig { count: 6, tries: 20, seed: 1 }).0, new);
        // No shared landmark: nothing can be made, and the report says so.
        let apart = vec![vec![1, 2], vec![3, 4]];
        let (none, r) = stitch(&apart, &StitchConfig { count: 3, tries: 5, seed: 0 });
        assert!(none.is_empty());
        assert_eq!(r, StitchReport { before: 2, made: 0, failed: 3 });
        // A sequence that ends where another passes through is extended by it.
        let ends = vec![vec![1, 2], vec![5, 2, 6]];
        let (ext, _) = stitch(&ends, &StitchConfig { count: 8, tries: 20, seed: 3 });
        assert!(ext.contains(&vec![1, 2, 6]), "{ext:?}");
        assert!(
            ext.iter().all(|s| s == &vec![1, 2, 6]),
            "b = 5 2 6 cut at its last landmark gives nothing new: {ext:?}"
        );
    }
}
