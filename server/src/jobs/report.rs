//! The reports of a sweep (../shared/ref/CIQL.md: Table I, Figure 4, the alignment figure,
//! completion time and table touches), aggregated over the jobs that succeeded. [`gather`]
//! reads what the finished jobs left (their re-tested best, and the returns their policies
//! recover over their own demonstrations); the rest is pure: tables and markdown.
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::learn::objectives::Algorithm;
use crate::learn::reward;
use crate::learn::train::Evaluation;
use crate::serving::PolicyCache;
use crate::store::{Store, SweepRow};

/// The sweep's succeeded jobs as report input, and how many jobs it left out (not
/// succeeded, or without an evaluation or a policy).
pub async fn gather(
    store: &Store,
    policies: &Arc<PolicyCache>,
    sweep: &SweepRow,
) -> Result<(Vec<Finished>, usize)> {
    let mut finished = Vec::new();
    let mut left_out = 0;
    for (cell, job) in &sweep.jobs {
        // The re-tested best (jobs from before the re-test: their last evaluation).
        let evaluation = job.best_tested.or(job.last_evaluation);
        let (Some(evaluation), Some(policy), crate::jobs::JobState::Succeeded) =
            (evaluation, job.policy_id, job.state)
        else {
            left_out += 1;
            continue;
        };
        let dataset = store
            .dataset(cell.dataset_id)
            .await
            .map(|d| d.name)
            .unwrap_or_else(|_| format!("dataset {} (deleted)", cell.dataset_id));
        // The returns the job's policy recovers over its own demonstrations.
        let (returns, pearson) = match store.dataset_demos(cell.dataset_id).await {
            Ok(demos) => {
                let (p, c) = policies.checkpoint(policy, "").await?;
                let cache = policies.clone();
                let alignment = tokio::task::spawn_blocking(move || {
                    cache.load_learner(&p, &c).map(|l| reward::alignment(&l, &demos))
                })
                .await
                .map_err(|e| Error::Internal(e.into()))??;
                (
                    alignment
                        .trajectories
                        .iter()
                        .map(|t| (t.length, t.discounted_return))
                        .collect(),
                    alignment.pearson_return_length,
                )
            }
            Err(_) => (Vec::new(), None),
        };
        finished.push(Finished {
            algorithm: cell.algorithm.clone(),
            dataset,
            theta_n_deg: cell.theta_n_deg,
            seed: cell.seed,
            evaluation,
            returns,
            pearson_return_length: pearson,
        });
    }
    Ok((finished, left_out))
}

/// One succeeded job of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Finished {
    pub algorithm: String,
    pub dataset: String,
    pub theta_n_deg: f64,
    pub seed: u64,
    /// Its best checkpoint's re-test (jobs from before the re-test: their last evaluation).
    pub evaluation: Evaluation,
    /// (length, recovered discounted return) of each trajectory of its own dataset.
    pub returns: Vec<(usize, f64)>,
    pub pearson_return_length: Option<f64>,
}

/// Mean and sample standard deviation over jobs; for success rates also the successes and
/// episodes of all of them pooled, for their 95% Wilson interval.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stat {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
    /// Pooled over the jobs (0 where the values are not success rates).
    pub successes: usize,
    pub episodes: usize,
}

impl Stat {
    pub fn of(values: impl IntoIterator<Item = f64>) -> Self {
        let v: Vec<f64> = values.into_iter().collect();
        let n = v.len();
        if n == 0 {
            return Self::default();
        }
        let mean = v.iter().sum::<f64>() / n as f64;
        let std = if n > 1 {
            (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        Self { mean, std, n, successes: 0, episodes: 0 }
    }

    /// Success rates of evaluations, each given as (successes, episodes).
    pub fn of_rates(counts: impl IntoIterator<Item = (usize, usize)>) -> Self {
        let counts: Vec<(usize, usize)> = counts.into_iter().collect();
        let stat =
            Self::of(counts.iter().map(|&(k, n)| if n == 0 { 0.0 } else { k as f64 / n as f64 }));
        Self {
            successes: counts.iter().map(|c| c.0).sum(),
            episodes: counts.iter().map(|c| c.1).sum(),
            ..stat
        }
    }

    /// The pooled rate's 95% Wilson interval.
    pub fn ci95(&self) -> (f64, f64) {
        crate::learn::train::wilson_ci95(self.successes, self.episodes)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct AlgorithmSummary {
    pub algorithm: String,
    /// Mean over jobs of each job's Pearson r.
    pub pearson_return_length: Option<f64>,
    pub completion_steps: Stat,
    pub table_touches: Stat,
    pub grasp_success: Stat,
    pub lift_success: Stat,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// The paper's order: IQ-Learn, IQ-Learn(filter), CIQL-E, CIQL-A (those present).
    pub algorithms: Vec<String>,
    /// Table I at `table_theta`: (dataset, one cell per algorithm) of grasp success.
    pub table_theta: f64,
    pub by_dataset: Vec<(String, Vec<Stat>)>,
    /// Figure 4: (theta_n, one cell per algorithm) over every dataset and seed.
    pub by_theta: Vec<(f64, Vec<Stat>)>,
    pub summaries: Vec<AlgorithmSummary>,
    pub counted: usize,
    pub left_out: usize,
}

fn ordered_unique<T: PartialEq + Clone>(items: impl IntoIterator<Item = T>) -> Vec<T> {
    let mut out = Vec::new();
    for i in items {
        if !out.contains(&i) {
            out.push(i);
        }
    }
    out
}

pub fn build(jobs: &[Finished], left_out: usize) -> Report {
    let present = ordered_unique(jobs.iter().map(|j| j.algorithm.clone()));
    let mut algorithms: Vec<String> = Algorithm::ALL
        .iter()
        .map(|a| a.name().to_owned())
        .filter(|a| present.contains(a))
        .collect();
    algorithms.extend(present.into_iter().filter(|a| Algorithm::parse(a).is_err()));
    let thetas = {
        let mut t = ordered_unique(jobs.iter().map(|j| j.theta_n_deg));
        t.sort_by(f64::total_cmp);
        t
    };
    // Table I is at the paper's 60 degrees where the sweep has it, else its first angle.
    let table_theta = thetas
        .iter()
        .copied()
        .find(|t| (*t - 60.0).abs() < 1e-9)
        .or_else(|| thetas.first().copied())
        .unwrap_or(60.0);
    let cell = |keep: &dyn Fn(&Finished) -> bool, algorithm: &str| {
        Stat::of_rates(
            jobs.iter()
                .filter(|j| j.algorithm == algorithm && keep(j))
                .map(|j| (j.evaluation.grasps(), j.evaluation.episodes)),
        )
    };
    let by_dataset = ordered_unique(jobs.iter().map(|j| j.dataset.clone()))
        .into_iter()
        .map(|d| {
            let cells = algorithms
                .iter()
                .map(|a| cell(&|j: &Finished| j.dataset == d && j.theta_n_deg == table_theta, a))
                .collect();
            (d, cells)
        })
        .collect();
    let by_theta = thetas
        .iter()
        .map(|&t| {
            (t, algorithms.iter().map(|a| cell(&|j: &Finished| j.theta_n_deg == t, a)).collect())
        })
        .collect();
    let summaries = algorithms
        .iter()
        .map(|a| {
            let mine: Vec<&Finished> = jobs.iter().filter(|j| &j.algorithm == a).collect();
            let rs: Vec<f64> = mine.iter().filter_map(|j| j.pearson_return_length).collect();
            AlgorithmSummary {
                algorithm: a.clone(),
                pearson_return_length: (!rs.is_empty())
                    .then(|| rs.iter().sum::<f64>() / rs.len() as f64),
                completion_steps: Stat::of(mine.iter().map(|j| j.evaluation.mean_episode_length)),
                table_touches: Stat::of(mine.iter().map(|j| j.evaluation.mean_table_touches)),
                grasp_success: Stat::of_rates(
                    mine.iter().map(|j| (j.evaluation.grasps(), j.evaluation.episodes)),
                ),
                lift_success: Stat::of_rates(
                    mine.iter().map(|j| (j.evaluation.lifts(), j.evaluation.episodes)),
                ),
            }
        })
        .collect();
    Report {
        algorithms,
        table_theta,
        by_dataset,
        by_theta,
        summaries,
        counted: jobs.len(),
        left_out,
    }
}

/// A rate cell: mean ± sd over the n jobs, then the pooled rate's 95% Wilson interval and
/// its episodes.
fn pct(s: &Stat) -> String {
    if s.n == 0 {
        return "-".to_owned();
    }
    let (low, high) = s.ci95();
    format!(
        "{:.1} ± {:.1} (n={}); [{:.0}, {:.0}] of {}",
        100.0 * s.mean,
        100.0 * s.std,
        s.n,
        100.0 * low,
        100.0 * high,
        s.episodes
    )
}

fn plain(s: &Stat, digits: usize) -> String {
    if s.n == 0 { "-".to_owned() } else { format!("{:.digits$} ± {:.digits$}", s.mean, s.std) }
}

/// The report as markdown: the tables (figures are drawn by the client from the data).
pub fn markdown(title: &str, r: &Report) -> String {
    let mut md = format!(
        "# {title}\n\n{} jobs counted (succeeded), {} left out (failed, cancelled or unfinished).\n",
        r.counted, r.left_out
    );
    let header = |first: &str| {
        format!(
            "| {first} | {} |\n|---|{}\n",
            r.algorithms.join(" | "),
            "---|".repeat(r.algorithms.len())
        )
    };
    md += &format!(
        "\n## Table I: grasp success (%) by dataset, theta_n = {} degrees\n\nEach job counts with its served checkpoint's re-test on held-out episodes (the best of its kept checkpoints and its last, re-tested; jobs from before the re-test count with their last evaluation). Mean ± standard deviation over training seeds; then the 95% Wilson interval of all their episodes pooled, and how many.\n\n",
        r.table_theta
    );
    md += &header("dataset");
    for (d, cells) in &r.by_dataset {
        md += &format!("| {d} | {} |\n", cells.iter().map(pct).collect::<Vec<_>>().join(" | "));
    }
    md += "\n## Grasp success (%) against the noise angle theta_n (Figure 4)\n\nOver every dataset and seed of the sweep.\n\n";
    md += &header("theta_n (degrees)");
    for (t, cells) in &r.by_theta {
        md += &format!("| {t} | {} |\n", cells.iter().map(pct).collect::<Vec<_>>().join(" | "));
    }
    md += "\n## Per algorithm\n\n| algorithm | grasp success (%) | lift success (%) | completion (actions) | table touches per episode | Pearson r of return with length |\n|---|---|---|---|---|---|\n";
    for s in &r.summaries {
        let r = s.pearson_return_length.map_or("-".to_owned(), |p| format!("{p:.3}"));
        md += &format!(
            "| {} | {} | {} | {} | {} | {r} |\n",
            s.algorithm,
            pct(&s.grasp_success),
            pct(&s.lift_success),
            plain(&s.completion_steps, 1),
            plain(&s.table_touches, 2)
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(algorithm: &str, dataset: &str, theta: f64, seed: u64, success: f64) -> Finished {
        Finished {
            algorithm: algorithm.into(),
            dataset: dataset.into(),
            theta_n_deg: theta,
            seed,
            evaluation: Evaluation {
                episodes: 10,
                grasp_success_rate: success,
                lift_success_rate: success / 2.0,
                mean_episode_length: 200.0,
                mean_table_touches: 1.0,
            },
            returns: vec![(100, 2.0), (200, 1.0)],
            pearson_return_length: Some(-1.0),
        }
    }

    #[test]
    fn cells_are_mean_and_std_over_seeds_in_the_papers_algorithm_order() {
        let jobs = [
            job("ciql-a", "bwf", 60.0, 0, 0.6),
            job("ciql-a", "bwf", 60.0, 1, 0.8),
            job("iq-learn", "bwf", 60.0, 0, 0.2),
            job("ciql-a", "bwf", 30.0, 0, 0.4),
        ];
        let r = build(&jobs, 2);
        assert_eq!(r.algorithms, ["iq-learn", "ciql-a"]);
        assert_eq!(r.table_theta, 60.0);
        let (d, cells) = &r.by_dataset[0];
        assert_eq!(d, "bwf");
        assert_eq!((cells[0].mean, cells[0].n), (0.2, 1));
        assert!(
            (cells[1].mean - 0.7).abs() < 1e-12
                && (cells[1].std - 0.1414213562).abs() < 1e-9
                && cells[1].n == 2
        );
        assert_eq!(r.by_theta.iter().map(|(t, _)| *t).collect::<Vec<_>>(), [30.0, 60.0]);
        assert_eq!(r.by_theta[0].1[0].n, 0, "no IQ-Learn job at 30 degrees");
        let md = markdown("Sweep 1", &r);
        // Pooled: 2 of 10 episodes (Wilson [5.7%, 51.0%]) and 6 + 8 of 20 ([48.1%, 85.5%]).
        assert_eq!((cells[1].successes, cells[1].episodes), (14, 20));
        let (low, high) = cells[1].ci95();
        assert!(
            (low - 0.481_027_181_646_476_5).abs() < 1e-12
                && (high - 0.854_522_755_132_395_6).abs() < 1e-12,
            "({low}, {high})"
        );
        assert!(
            md.contains(
                "| bwf | 20.0 ± 0.0 (n=1); [6, 51] of 10 | 70.0 ± 14.1 (n=2); [48, 85] of 20 |"
            ),
            "{md}"
        );
        assert!(md.contains("| 30 | - | 40.0 ± 0.0 (n=1); [17, 69] of 10 |"), "{md}");
        assert!(md.contains("4 jobs counted") && md.contains("2 left out"));
        assert_eq!(r.summaries[1].pearson_return_length, Some(-1.0));
    }
}
