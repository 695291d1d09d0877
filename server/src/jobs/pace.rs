//! How long jobs have left: the updates they still have to run and the rate they run at.
//! Each running job's rate is its attempt's mean so far (screenings included), as of its
//! newest progress event; re-tests after the last update are not counted.
use super::JobState;
use crate::store::JobRow;

/// The time left of one job or of a group of them (a sweep's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pace {
    /// Updates the unfinished jobs (queued, held or running) still have to run.
    pub updates_left: u64,
    /// The running jobs' rates summed; none while no job runs with a rate yet.
    pub updates_per_sec: Option<f64>,
}

impl Pace {
    /// One running attempt's: `updates_left` at its mean `rate` so far (none unless positive).
    pub fn of_attempt(updates_left: u64, rate: f64) -> Pace {
        Pace { updates_left, updates_per_sec: (rate > 0.0).then_some(rate) }
    }

    pub fn of<'a>(jobs: impl IntoIterator<Item = &'a JobRow>) -> Pace {
        let (mut updates_left, mut rate) = (0, None::<f64>);
        for j in jobs {
            if j.state.is_finished() {
                continue;
            }
            updates_left += j.last_update().saturating_sub(j.step);
            if let Some(r) = j.updates_per_sec.filter(|r| j.state == JobState::Running && *r > 0.0)
            {
                rate = Some(rate.unwrap_or(0.0) + r);
            }
        }
        Pace { updates_left, updates_per_sec: rate }
    }

    /// Seconds to the last update at the running jobs' combined rate: a group assumes that
    /// rate holds as its queued jobs take the places of the ones that end.
    pub fn eta_s(&self) -> Option<f64> {
        self.updates_per_sec.map(|r| self.updates_left as f64 / r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(state: JobState, step: u64, rate: Option<f64>) -> JobRow {
        let sample = JobRow::sample(1, crate::learn::objectives::Algorithm::CiqlA, 0);
        JobRow { state, updates: 1000, step, updates_per_sec: rate, ..sample }
    }

    #[test]
    fn a_running_job_has_its_updates_left_at_its_rate_and_others_none() {
        let running = Pace::of([&job(JobState::Running, 400, Some(20.0))]);
        assert_eq!(running, Pace { updates_left: 600, updates_per_sec: Some(20.0) });
        assert_eq!(running.eta_s(), Some(30.0));
        assert_eq!(running, Pace::of_attempt(600, 20.0));
        assert_eq!(Pace::of_attempt(600, 0.0).eta_s(), None, "no rate yet");
        // Before its attempt's first progress event; queued with a rate from its last attempt.
        for j in [job(JobState::Running, 0, None), job(JobState::Queued, 400, Some(20.0))] {
            let p = Pace::of([&j]);
            assert_eq!((p.updates_per_sec, p.eta_s()), (None, None), "{:?}", j.state);
        }
        let done = Pace::of([&job(JobState::Succeeded, 1000, Some(20.0))]);
        assert_eq!(done, Pace { updates_left: 0, updates_per_sec: None });
        let testing = Pace::of([&job(JobState::Running, 1000, Some(20.0))]);
        assert_eq!(testing.eta_s(), Some(0.0), "its updates done, it re-tests");
        let stopped =
            JobRow { stopped_early_at: Some(400), ..job(JobState::Running, 400, Some(20.0)) };
        assert_eq!(Pace::of([&stopped]).eta_s(), Some(0.0), "stopped early, it re-tests");
    }

    #[test]
    fn a_group_counts_every_unfinished_job_at_the_running_ones_combined_rate() {
        let jobs = [
            job(JobState::Running, 500, Some(30.0)),
            job(JobState::Running, 200, Some(10.0)),
            job(JobState::Queued, 0, None),
            job(JobState::Failed, 300, Some(50.0)),
            job(JobState::Cancelled, 0, None),
        ];
        let p = Pace::of(&jobs);
        assert_eq!(p, Pace { updates_left: 500 + 800 + 1000, updates_per_sec: Some(40.0) });
        assert_eq!(p.eta_s(), Some(2300.0 / 40.0));
    }
}
