//! `metrics.csv`, a training run's metric rows: `stage,step,metric,value` under a header.
//! The one place its format is written and read: training and fine-tuning write rows with
//! [`line`], the TensorBoard copy and `qphil plot` read them with [`rows`].

/// The file's first line.
pub const HEADER: &str = "stage,step,metric,value\n";

/// One row: metric `metric` of stage `stage` at `step`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Row<'a> {
    pub stage: &'a str,
    pub step: u64,
    pub metric: &'a str,
    pub value: f64,
}

/// A row as its line in the file (newline included).
pub fn line(stage: &str, step: impl std::fmt::Display, metric: &str, value: f64) -> String {
    format!("{stage},{step},{metric},{value}\n")
}

/// Whether `text` starts with the header.
pub fn has_header(text: &str) -> bool {
    text.lines().next().map(str::trim) == Some(HEADER.trim_end())
}

/// The rows after the header line, blank lines skipped; a line that is not a row is
/// `Err((line number from 1, the line))`.
pub fn rows(text: &str) -> impl Iterator<Item = Result<Row<'_>, (usize, &str)>> {
    text.lines().enumerate().skip(1).filter(|(_, l)| !l.trim().is_empty()).map(|(n, l)| {
        let f: Vec<&str> = l.splitn(4, ',').collect();
        match (f.as_slice(), f.get(1).map(|s| s.parse::<u64>()), f.get(3).map(|s| s.parse::<f64>())) {
            ([stage, _, metric, _], Some(Ok(step)), Some(Ok(value))) => Ok(Row { stage, step, metric, value }),
            _ => Err((n + 1, l)),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_read_back_as_rows_and_bad_lines_are_numbered() {
        let text = format!(
            "{HEADER}{}\n{}bad row\n",
            line("actor", 600, "actor/loss", 0.25).trim_end(),
            line("a", 1, "x", -1.5)
        );
        assert!(has_header(&text));
        let r: Vec<_> = rows(&text).collect();
        assert_eq!(r[0], Ok(Row { stage: "actor", step: 600, metric: "actor/loss", value: 0.25 }));
        assert_eq!(r[1], Ok(Row { stage: "a", step: 1, metric: "x", value: -1.5 }));
        assert_eq!(r[2], Err((4, "bad row")));
        assert!(!has_header("step,value\n"));
    }
}
