//! A dataset's rows grouped by episode, for sampling pairs in time and relabelling goals.

use std::ops::Range;

use crate::dataset::Dataset;

/// Which episode each row is in, and each episode's rows.
#[derive(Clone, Debug, PartialEq)]
pub struct Episodes {
    pub of_row: Vec<usize>,
    pub ranges: Vec<Range<usize>>,
}

impl Episodes {
    pub fn new(dataset: &Dataset) -> Episodes {
        let ranges = dataset.episodes();
        let mut of_row = vec![0; dataset.len()];
        for (e, r) in ranges.iter().enumerate() {
            of_row[r.clone()].iter_mut().for_each(|v| *v = e);
        }
        Episodes { of_row, ranges }
    }

    /// The end (exclusive) of `row`'s episode (0 for a row in no episode).
    pub fn end(&self, row: usize) -> usize {
        self.ranges.get(self.of_row[row]).map_or(0, |r| r.end)
    }
}
