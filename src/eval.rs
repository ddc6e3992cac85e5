//! Evaluation (METHOD.md 2, as VPR-Bench computes it): Recall@N, the precision-recall
//! curve of the best matches, AUC-PR and extended precision.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// For each query, which reference indices are correct.
#[derive(Debug, Clone)]
pub enum GroundTruth {
    /// Query i matches reference j when |i - j| <= tolerance (aligned traverses).
    Tolerance(usize),
    /// Explicit lists: the correct references of each query a file (or caller) names.
    Lists(TruthRows),
}

/// The rows of a ground-truth file, by query index. Held sparse: memory follows the
/// rows the file has, never the numbers written in them. A query without a row has no
/// true match (off the map, as an empty row says).
#[derive(Debug, Clone, Default)]
pub struct TruthRows {
    rows: BTreeMap<usize, Vec<usize>>,
    /// The file and the line of each query's row, for messages (none for lists a
    /// caller gives).
    source: Option<PathBuf>,
    lines: BTreeMap<usize, usize>,
}

impl TruthRows {
    /// Query `i`'s correct references are `lists[i]`.
    pub fn from_lists(lists: Vec<Vec<usize>>) -> TruthRows {
        TruthRows { rows: lists.into_iter().enumerate().collect(), ..TruthRows::default() }
    }

    /// Sets query `q`'s correct references (ground truth decided as queries come, from
    /// their positions).
    pub fn insert(&mut self, q: usize, references: Vec<usize>) {
        self.rows.insert(q, references);
    }

    /// Query `q`'s correct references (empty: none).
    pub fn get(&self, q: usize) -> &[usize] {
        self.rows.get(&q).map_or(&[], Vec::as_slice)
    }

    /// Where query `q`'s row is, for a message: "FILE line N" or "query q".
    fn place(&self, q: usize) -> String {
        match (&self.source, self.lines.get(&q)) {
            (Some(p), Some(l)) => format!("{} line {l}", p.display()),
            _ => format!("query {q}"),
        }
    }
}

impl GroundTruth {
    /// Reads a CSV with header `query_index,reference_indices` (`;`-separated lists).
    pub fn from_csv(path: &Path) -> Result<GroundTruth> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let bad = |line: usize, reason: String| Error::GroundTruth {
            path: path.to_path_buf(),
            reason: format!("line {line}: {reason}"),
        };
        // Spreadsheets save CSV with a byte-order mark.
        let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
        let mut lines = text.lines().enumerate();
        match lines.next() {
            Some((_, h)) if h.trim() == "query_index,reference_indices" => {}
            Some((_, h)) => {
                return Err(bad(1, format!("the header must be `query_index,reference_indices`, not {:?}", h.trim())))
            }
            None => {
                return Err(bad(1, "the file is empty: the header `query_index,reference_indices` is missing".into()))
            }
        }
        let mut truth = TruthRows { source: Some(path.to_path_buf()), ..TruthRows::default() };
        for (i, line) in lines {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let (q, refs) =
                line.split_once(',').ok_or_else(|| bad(i + 1, format!("expected two fields, got {line:?}")))?;
            let q: usize =
                q.trim().parse().map_err(|_| bad(i + 1, format!("query index {q:?} is not a non-negative integer")))?;
            let refs = refs
                .split(';')
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(|s| {
                    s.parse::<usize>()
                        .map_err(|_| bad(i + 1, format!("reference index {s:?} is not a non-negative integer")))
                })
                .collect::<Result<Vec<_>>>()?;
            if let Some(first) = truth.lines.get(&q) {
                return Err(bad(i + 1, format!("query {q} is listed twice (first on line {first})")));
            }
            truth.lines.insert(q, i + 1);
            truth.rows.insert(q, refs);
        }
        if truth.rows.is_empty() {
            return Err(Error::GroundTruth {
                path: path.to_path_buf(),
                reason: "it has a header but no rows: every query would count as off the map".into(),
            });
        }
        Ok(GroundTruth::Lists(truth))
    }

    /// Whether reference `r` is correct for query `q`.
    pub fn is_correct(&self, q: usize, r: usize) -> bool {
        match self {
            GroundTruth::Tolerance(t) => q.abs_diff(r) <= *t,
            GroundTruth::Lists(l) => l.get(q).contains(&r),
        }
    }

    /// The middle one of query `q`'s correct references (of `references`), if any.
    pub fn truth(&self, q: usize, references: usize) -> Option<usize> {
        match self {
            GroundTruth::Tolerance(_) => (q < references).then_some(q),
            GroundTruth::Lists(l) => l.get(q).get(l.get(q).len() / 2).copied(),
        }
    }

    /// Checks the lists against the traverses: a reference index past the reference
    /// traverse is an error naming its line. When the query traverse's length is known
    /// (`queries`), rows for queries it does not have and queries without a row are
    /// returned as warnings (a run on part of a drive uses part of its ground truth).
    pub fn check(&self, queries: Option<usize>, references: usize, path: &Path) -> Result<Vec<String>> {
        let GroundTruth::Lists(l) = self else { return Ok(Vec::new()) };
        if let Some((q, r)) = l.rows.iter().find_map(|(q, v)| v.iter().find(|&&r| r >= references).map(|r| (*q, *r))) {
            return Err(Error::GroundTruth {
                path: path.to_path_buf(),
                reason: format!(
                    "{}: names reference {r}, but the reference traverse has {references} frames",
                    l.place(q)
                ),
            });
        }
        let mut warnings = Vec::new();
        let Some(queries) = queries else { return Ok(warnings) };
        let beyond = l.rows.range(queries..);
        if let Some((&q, _)) = beyond.clone().next() {
            let n = beyond.count();
            warnings.push(format!(
                "{}: {n} row(s) name queries the query traverse does not have (it has {queries} frames), from query \
                 {q} ({}); they are not used",
                path.display(),
                l.place(q)
            ));
        }
        let missing = (0..queries).filter(|q| !l.rows.contains_key(q)).count();
        if missing > 0 {
            let first = (0..queries).find(|q| !l.rows.contains_key(q)).unwrap_or(0);
            warnings.push(format!(
                "{}: {missing} of the {queries} queries have no row (the first: query {first}); they count as off \
                 the map (no true match)",
                path.display()
            ));
        }
        Ok(warnings)
    }
}

/// scikit-learn's `precision_recall_curve(matches, scores)`: one point per distinct
/// score (descending thresholds, returned in ascending order), then the final point
/// precision 1, recall 0.
#[derive(Debug, Clone, PartialEq)]
pub struct PrCurve {
    pub precision: Vec<f64>,
    pub recall: Vec<f64>,
    pub thresholds: Vec<f64>,
}

/// Computes the PR curve of binary `matches` ranked by `scores`.
pub fn precision_recall_curve(matches: &[bool], scores: &[f64]) -> PrCurve {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    // Descending by score; stable, like numpy's mergesort in scikit-learn.
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let (mut tps, mut fps, mut thr) = (Vec::new(), Vec::new(), Vec::new());
    let (mut tp, mut fp) = (0.0f64, 0.0f64);
    for (i, &o) in order.iter().enumerate() {
        if matches[o] {
            tp += 1.0;
        } else {
            fp += 1.0;
        }
        let last = i + 1 == order.len() || scores[order[i + 1]] != scores[o];
        if last {
            tps.push(tp);
            fps.push(fp);
            thr.push(scores[o]);
        }
    }
    let total_tp = tp;
    let mut precision: Vec<f64> =
        tps.iter().zip(&fps).map(|(t, f)| if t + f > 0.0 { t / (t + f) } else { 0.0 }).collect();
    let mut recall: Vec<f64> = tps.iter().map(|t| if total_tp > 0.0 { t / total_tp } else { 1.0 }).collect();
    precision.reverse();
    recall.reverse();
    thr.reverse();
    precision.push(1.0);
    recall.push(0.0);
    PrCurve { precision, recall, thresholds: thr }
}

/// Trapezoidal area under a curve whose x is monotonic (scikit-learn's `auc`).
pub fn auc(x: &[f64], y: &[f64]) -> f64 {
    let mut area = 0.0;
    for i in 1..x.len() {
        area += (x[i] - x[i - 1]) * (y[i] + y[i - 1]) / 2.0;
    }
    let decreasing = x.windows(2).all(|w| w[1] <= w[0]);
    if decreasing {
        -area
    } else {
        area
    }
}

/// The metrics of one run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Metrics {
    pub queries: usize,
    pub references: usize,
    /// (N, Recall@N) for N in 1, 5, 10.
    pub recall_at: Vec<(usize, f64)>,
    pub auc_pr: f64,
    pub extended_precision: f64,
    #[serde(skip)]
    pub curve: PrCurve,
}

/// Extended precision `(P_R0 + R_P100) / 2`.
pub fn extended_precision(c: &PrCurve) -> f64 {
    let n = c.precision.len();
    if n < 2 {
        return 0.0;
    }
    let p_r0 = c.precision[n - 2];
    let r_p100 = if p_r0 < 1.0 {
        0.0
    } else {
        c.precision.iter().zip(&c.recall).filter(|(p, _)| **p >= 1.0).map(|(_, r)| *r).fold(0.0, f64::max)
    };
    (p_r0 + r_p100) / 2.0
}

/// Evaluates ranked results: `top[q]` are query q's best references, best first, and
/// `best_scores[q]` the score of `top[q][0]`.
pub fn evaluate(top: &[Vec<usize>], best_scores: &[f64], references: usize, gt: &GroundTruth) -> Metrics {
    let q = top.len();
    let recall_at = [1usize, 5, 10]
        .iter()
        .map(|&n| {
            let hits = top.iter().enumerate().filter(|(i, t)| t.iter().take(n).any(|&r| gt.is_correct(*i, r))).count();
            (n, if q > 0 { hits as f64 / q as f64 } else { 0.0 })
        })
        .collect();
    let matches: Vec<bool> =
        top.iter().enumerate().map(|(i, t)| t.first().is_some_and(|&r| gt.is_correct(i, r))).collect();
    let curve = precision_recall_curve(&matches, best_scores);
    // Trapezoids over a curve whose values are all in [0, 1] can overshoot 1 by an ulp.
    let auc_pr = auc(&curve.recall, &curve.precision).clamp(0.0, 1.0);
    Metrics { queries: q, references, recall_at, auc_pr, extended_precision: extended_precision(&curve), curve }
}
