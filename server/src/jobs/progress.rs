//! What each report of a training run becomes for its job: the event stored (and the change
//! to the job's row that goes with it), whether the run's saves are published first, and
//! whether the report is one at which the run may be stopped. Pure: the runner
//! ([`super::scheduler`]) does the storing, publishing and stopping.
use super::Event;
use super::pace::Pace;
use crate::learn::train::Progress;
use crate::store::JobChange;

/// What one report asks of the runner.
#[derive(Debug, Clone, PartialEq)]
pub struct Mapped {
    /// The event to store, with the job's change.
    pub record: Option<(Event, JobChange)>,
    /// Publish the job's saves (a whole run was just saved) before storing the event.
    pub publish: bool,
    /// The run asks here whether to go on: cancel, hold, a lost lease or the server stopping
    /// stop it at this report.
    pub may_stop: bool,
}

/// The mapping of one job's attempt, with what it carries from report to report.
#[derive(Debug, Clone)]
pub struct ProgressMap {
    /// The job's budget and its progress-report interval.
    pub updates: u64,
    pub report_every: u64,
    /// The update the attempt started from (its rate counts the updates since).
    pub first: u64,
    /// The job's `patience` setting, carried into the stopped-early event.
    pub patience: u64,
    /// The best screening's grasp rate so far (the job's best until the re-test).
    pub best_screened: Option<f64>,
}

impl ProgressMap {
    /// The report `p`, `elapsed_s` seconds into the attempt.
    pub fn map(&mut self, p: &Progress, elapsed_s: f64) -> Mapped {
        let stored = |event, change| Mapped {
            record: Some((event, change)),
            publish: false,
            may_stop: false,
        };
        match p {
            Progress::Update { step, metrics } => {
                let step = *step as u64;
                let due = step.is_multiple_of(self.report_every.max(1)) || step == self.updates;
                let record = due.then(|| {
                    let rate = step.saturating_sub(self.first) as f64 / elapsed_s.max(1e-9);
                    let pace = Pace::of_attempt(self.updates.saturating_sub(step), rate);
                    let event = Event::Progress {
                        step,
                        updates: self.updates,
                        losses: *metrics,
                        updates_per_sec: rate,
                        eta_s: pace.eta_s().unwrap_or(0.0),
                    };
                    let change = JobChange {
                        step: Some(step),
                        updates_per_sec: Some(rate),
                        ..JobChange::default()
                    };
                    (event, change)
                });
                Mapped { record, publish: false, may_stop: true }
            }
            Progress::Testing => Mapped { record: None, publish: false, may_stop: true },
            Progress::Screened { step, evaluation, kept } => {
                // Until the re-test, the job's best is its best screening (by grasp, the rate
                // the job reports).
                let better = self.best_screened.is_none_or(|b| evaluation.grasp_success_rate > b);
                if better {
                    self.best_screened = Some(evaluation.grasp_success_rate);
                }
                let change = JobChange {
                    step: Some(*step as u64),
                    last_evaluation: Some(*evaluation),
                    best_success: better.then_some(evaluation.grasp_success_rate),
                    ..JobChange::default()
                };
                let event =
                    Event::Screened { step: *step as u64, evaluation: *evaluation, kept: *kept };
                stored(event, change)
            }
            Progress::StoppedEarly { step, best_step } => stored(
                Event::StoppedEarly {
                    step: *step as u64,
                    best_step: *best_step as u64,
                    patience: self.patience,
                },
                JobChange { stopped_early_at: Some(*step as u64), ..JobChange::default() },
            ),
            Progress::Tested(test) => {
                let event = Event::Tested {
                    step: test.step as u64,
                    last: test.last,
                    evaluation: test.evaluation,
                    seeds: test.seeds.clone(),
                };
                // The last checkpoint's re-test is the job's newest evaluation.
                let last_evaluation = test.last.then_some(test.evaluation);
                Mapped {
                    record: Some((event, JobChange { last_evaluation, ..JobChange::default() })),
                    publish: false,
                    may_stop: true,
                }
            }
            // `last` and `best` reach the bucket once, before the policy registers.
            Progress::CheckpointSaved { step, best } => stored(
                Event::Checkpoint {
                    step: *step as u64,
                    kind: if *best { "best" } else { "last" }.to_owned(),
                },
                JobChange::default(),
            ),
            Progress::RunSaved { step } => Mapped {
                record: Some((
                    Event::Checkpoint { step: *step as u64, kind: "resume".to_owned() },
                    JobChange::default(),
                )),
                publish: true,
                may_stop: false,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::learner::UpdateMetrics;
    use crate::learn::protocol::Test;
    use crate::learn::train::Evaluation;

    fn map() -> ProgressMap {
        ProgressMap {
            updates: 1000,
            report_every: 100,
            first: 200,
            patience: 50,
            best_screened: None,
        }
    }

    fn evaluation(grasp: f64) -> Evaluation {
        Evaluation { episodes: 10, grasp_success_rate: grasp, ..Evaluation::default() }
    }

    #[test]
    fn updates_are_stored_every_report_interval_with_the_attempts_rate() {
        let mut m = map();
        let metrics = UpdateMetrics { critic_loss: 1.5, ..UpdateMetrics::default() };
        let quiet = m.map(&Progress::Update { step: 250, metrics }, 1.0);
        assert_eq!(quiet, Mapped { record: None, publish: false, may_stop: true });
        let due = m.map(&Progress::Update { step: 300, metrics }, 2.0);
        let (event, change) = due.record.expect("update 300 is reported");
        // 100 updates since the attempt's first (200) in 2 s: 50/s, 700 left: 14 s.
        assert_eq!(
            event,
            Event::Progress {
                step: 300,
                updates: 1000,
                losses: metrics,
                updates_per_sec: 50.0,
                eta_s: 14.0
            }
        );
        assert_eq!((change.step, change.updates_per_sec), (Some(300), Some(50.0)));
        assert!(due.may_stop && !due.publish);
        // The last update is reported whatever the interval.
        let last = m.map(&Progress::Update { step: 1000, metrics }, 10.0);
        assert!(last.record.is_some());
    }

    #[test]
    fn a_screening_is_the_jobs_best_until_a_better_one() {
        let mut m = map();
        let screened = |m: &mut ProgressMap, step, grasp| {
            let p = Progress::Screened { step, evaluation: evaluation(grasp), kept: true };
            m.map(&p, 1.0).record.expect("stored").1
        };
        assert_eq!(screened(&mut m, 1000, 0.3).best_success, Some(0.3));
        assert_eq!(screened(&mut m, 2000, 0.2).best_success, None);
        assert_eq!(screened(&mut m, 3000, 0.3).best_success, None, "an equal one is not better");
        let change = screened(&mut m, 4000, 0.5);
        assert_eq!((change.best_success, change.step), (Some(0.5), Some(4000)));
        assert_eq!(change.last_evaluation, Some(evaluation(0.5)));
    }

    #[test]
    fn saves_are_published_before_their_event_and_tests_may_stop_the_run() {
        let mut m = map();
        let saved = m.map(&Progress::RunSaved { step: 500 }, 1.0);
        assert!(saved.publish && !saved.may_stop);
        assert_eq!(saved.record.unwrap().0, Event::Checkpoint { step: 500, kind: "resume".into() });
        let best = m.map(&Progress::CheckpointSaved { step: 400, best: true }, 1.0);
        assert_eq!(best.record.unwrap().0, Event::Checkpoint { step: 400, kind: "best".into() });
        let test = Test { step: 1000, last: true, evaluation: evaluation(0.4), seeds: vec![] };
        let tested = m.map(&Progress::Tested(test), 1.0);
        assert!(tested.may_stop);
        assert_eq!(tested.record.unwrap().1.last_evaluation, Some(evaluation(0.4)));
        let testing = m.map(&Progress::Testing, 1.0);
        assert_eq!(testing, Mapped { record: None, publish: false, may_stop: true });
        let stopped = m.map(&Progress::StoppedEarly { step: 900, best_step: 850 }, 1.0);
        let (event, change) = stopped.record.unwrap();
        assert_eq!(event, Event::StoppedEarly { step: 900, best_step: 850, patience: 50 });
        assert_eq!(change.stopped_early_at, Some(900));
    }
}
