//! The reports of a sweep (docs/method.md section 12: Table I, Figure 4, the alignment figure,
//! completion time and table touches), aggregated over the jobs that succeeded. [`gather`]
//! reads what the finished jobs left (their re-tested best, and the returns their policies
//! recover over their own demonstrations); the rest is pure: tables and markdown.
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::jobs::JobState;
use crate::learn::objectives::Algorithm;
use crate::learn::reward;
use crate::learn::train::Evaluation;
use crate::serving::PolicyCache;
use crate::store::{JobRow, Store, SweepCell, SweepRow};

/// The sweeps' succeeded jobs as report input, and how many jobs they left out (not
/// succeeded, or without an evaluation or a policy). Several sweeps must pass
/// [`check_poolable`] first.
pub async fn gather(
    store: &Store,
    policies: &Arc<PolicyCache>,
    sweeps: &[SweepRow],
) -> Result<(Vec<Finished>, usize)> {
    let mut finished = Vec::new();
    let mut left_out = 0;
    for (cell, job) in sweeps.iter().flat_map(|s| &s.jobs) {
        // The re-tested best (jobs from before the re-test: their last evaluation).
        let evaluation = job.best_tested.or(job.last_evaluation);
        let (Some(evaluation), Some(policy), JobState::Succeeded) =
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

/// Whether one report may pool the jobs of these sweeps (in the request's order, field
/// `ids[i]`): each job's settings but the grid's axes (algorithm, dataset, theta_n, seed)
/// and how often it saved must be the first job's, and no cell (algorithm, dataset,
/// theta_n, seed) may be in two sweeps, except as a failed or cancelled job (a later sweep
/// may run again what an earlier one did not finish). A report of a single sweep passes.
pub fn check_poolable(sweeps: &[SweepRow]) -> Result<()> {
    let mut first: Option<(i64, serde_json::Value)> = None;
    let mut cells: Vec<(&SweepCell, i64, i64)> = Vec::new();
    for (i, sweep) in sweeps.iter().enumerate() {
        let field = || format!("ids[{i}]");
        for (cell, job) in &sweep.jobs {
            let settings = pooled_settings(job);
            match &first {
                None => first = Some((sweep.id, settings)),
                Some((first_sweep, expected)) => {
                    let mut differ = Vec::new();
                    differences("", expected, &settings, &mut differ);
                    if !differ.is_empty() {
                        return Err(Error::invalid(
                            field(),
                            format!(
                                "sweep {}'s job {} ran with other settings than sweep {first_sweep}'s jobs: {}; a report pools only jobs run alike",
                                sweep.id,
                                job.id,
                                differ.join(", ")
                            ),
                        ));
                    }
                }
            }
            if matches!(job.state, JobState::Failed | JobState::Cancelled) {
                continue;
            }
            if let Some((_, other_sweep, other_job)) = cells.iter().find(|(c, ..)| *c == cell) {
                return Err(Error::invalid(
                    field(),
                    format!(
                        "sweep {}'s job {} ({}, dataset {}, theta_n {}, seed {}) repeats sweep {other_sweep}'s job {other_job}",
                        sweep.id,
                        job.id,
                        cell.algorithm,
                        cell.dataset_id,
                        cell.theta_n_deg,
                        cell.seed
                    ),
                ));
            }
            cells.push((cell, sweep.id, job.id));
        }
    }
    Ok(())
}

/// A job's environment and training settings without what a grid varies (algorithm, seed,
/// theta_n) or what does not change the run (`checkpoint_every`), as JSON.
fn pooled_settings(job: &JobRow) -> serde_json::Value {
    let mut config = serde_json::to_value(&job.config).unwrap_or_default();
    if let Some(c) = config.as_object_mut() {
        c.remove("seed");
        c.remove("checkpoint_every");
        for (part, key) in [("learner", "algorithm"), ("confidence", "theta_n_deg")] {
            if let Some(p) = c.get_mut(part).and_then(|p| p.as_object_mut()) {
                p.remove(key);
            }
        }
    }
    serde_json::json!({ "env": job.env, "settings": config })
}

/// Where `b` differs from `a`, as `path (a's value against b's)`, settings paths without
/// the wrapper (`settings.learner.batch` is `learner.batch`).
fn differences(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys = x.keys().chain(y.keys().filter(|k| !x.contains_key(*k)));
            for k in keys {
                let sub = match path {
                    "" | "settings" => k.clone(),
                    _ => format!("{path}.{k}"),
                };
                let null = Value::Null;
                differences(&sub, x.get(k).unwrap_or(&null), y.get(k).unwrap_or(&null), out);
            }
        }
        _ if a != b => out.push(format!("{path} ({a} against {b})")),
        _ => {}
    }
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

    fn stored(id: i64, algorithm: Algorithm, seed: u64, theta: f64) -> (SweepCell, JobRow) {
        let mut job = JobRow::sample(id, algorithm, seed);
        job.config.confidence.theta_n_deg = theta;
        let cell =
            SweepCell { algorithm: job.algorithm.clone(), dataset_id: 1, theta_n_deg: theta, seed };
        (cell, job)
    }

    fn sweep(id: i64, jobs: Vec<(SweepCell, JobRow)>) -> SweepRow {
        SweepRow {
            id,
            name: format!("sweep {id}"),
            spec: serde_json::Value::Null,
            created_at: String::new(),
            jobs,
        }
    }

    fn refusal(sweeps: &[SweepRow]) -> (String, String) {
        match check_poolable(sweeps) {
            Err(Error::InvalidArgument { field, reason }) => (field, reason),
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn sweeps_pool_when_only_the_grids_axes_and_saving_differ() {
        let first = sweep(1, vec![stored(1, Algorithm::CiqlA, 0, 60.0)]);
        let (cell, mut job) = stored(7, Algorithm::IqLearn, 2, 30.0);
        job.config.checkpoint_every = 5000;
        let other = sweep(3, vec![(cell, job), stored(8, Algorithm::CiqlA, 1, 60.0)]);
        check_poolable(&[first.clone(), other]).unwrap();
        check_poolable(std::slice::from_ref(&first)).unwrap();
    }

    #[test]
    fn sweeps_run_otherwise_are_refused_naming_the_sweep_and_every_setting_that_differs() {
        let first = sweep(1, vec![stored(1, Algorithm::CiqlA, 0, 60.0)]);
        let (cell, mut job) = stored(9, Algorithm::CiqlA, 1, 60.0);
        job.config.lr_decay_updates = 0;
        job.config.learner.batch = 32;
        let (field, reason) = refusal(&[first.clone(), sweep(4, vec![(cell, job)])]);
        assert_eq!(field, "ids[1]");
        assert_eq!(
            reason,
            "sweep 4's job 9 ran with other settings than sweep 1's jobs: learner.batch (256 against 32), lr_decay_updates (60000 against 0); a report pools only jobs run alike"
        );
        let (cell, mut job) = stored(10, Algorithm::CiqlA, 1, 60.0);
        job.env = "other".into();
        let (_, reason) = refusal(&[first, sweep(5, vec![(cell, job)])]);
        assert!(reason.contains(": env (\"\" against \"other\");"), "{reason}");
    }

    #[test]
    fn a_cell_in_two_sweeps_is_refused_naming_both_jobs_unless_one_did_not_finish() {
        let first = sweep(1, vec![stored(1, Algorithm::CiqlA, 0, 60.0)]);
        let second = sweep(
            2,
            vec![stored(5, Algorithm::CiqlA, 1, 60.0), stored(6, Algorithm::CiqlA, 0, 60.0)],
        );
        assert_eq!(
            refusal(&[first.clone(), second]),
            (
                "ids[1]".to_owned(),
                "sweep 2's job 6 (ciql-a, dataset 1, theta_n 60, seed 0) repeats sweep 1's job 1"
                    .to_owned()
            )
        );
        // A cell one sweep did not finish may be run again by another.
        for state in [JobState::Failed, JobState::Cancelled] {
            let mut unfinished = first.clone();
            unfinished.jobs[0].1.state = state;
            let again = sweep(2, vec![stored(6, Algorithm::CiqlA, 0, 60.0)]);
            check_poolable(&[unfinished.clone(), again.clone()]).unwrap();
            check_poolable(&[again, unfinished]).unwrap();
        }
    }
}
