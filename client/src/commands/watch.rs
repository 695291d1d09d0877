//! `ciql watch`: a job followed live, its events as lines above a progress bar (or as
//! JSON lines), reconnecting from the last event seen.
use std::process::ExitCode;

use ciql_proto::v1 as pb;
use pb::job_event::Body;

use super::jobs::client;
use crate::Conn;
use crate::output::{self, event_json, percent, state_name};

/// A line above the progress bar, or on stdout where there is no bar (not a terminal).
fn say(bar: &indicatif::ProgressBar, json: bool, line: String) {
    if json {
        return;
    }
    if bar.is_hidden() {
        println!("{line}");
    } else {
        bar.println(line);
    }
}

/// What `ciql watch` shows of one job: the bar and what it carries between events.
struct View {
    id: i64,
    json: bool,
    bar: indicatif::ProgressBar,
    /// The last success rate seen, shown beside the losses.
    last_success: String,
    /// Without a terminal, the tenth of the budget last printed.
    reported_tenth: Option<u64>,
}

impl View {
    fn new(id: i64, json: bool) -> Self {
        let bar =
            if json { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(0) };
        bar.set_style(
            indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg}")
                .expect("template")
                .progress_chars("=> "),
        );
        bar.set_prefix(format!("job {id}"));
        Self { id, json, bar, last_success: String::from("-"), reported_tenth: None }
    }

    fn say(&self, line: String) {
        say(&self.bar, self.json, line);
    }

    /// Shows `event`; the exit code once the job has ended.
    fn event(&mut self, event: &pb::JobEvent) -> Option<ExitCode> {
        if self.json {
            println!("{}", event_json(event));
        }
        match &event.body {
            Some(Body::Snapshot(j)) => {
                self.bar.set_length(j.stopped_early_at.unwrap_or(j.updates));
                self.bar.set_position(j.step);
                if let Some(e) = &j.last_evaluation {
                    self.last_success = percent(e.grasp_success_rate);
                }
                self.bar.set_message(output::state_label(j.state, j.held));
            }
            Some(Body::Started(s)) => {
                if let Some(line) = started_line(s) {
                    self.say(line);
                }
            }
            Some(Body::Progress(p)) => self.progress(p),
            Some(Body::Evaluated(v)) => {
                let e = v.evaluation.unwrap_or_default();
                self.last_success = percent(e.grasp_success_rate);
                self.say(format!(
                    "update {}: grasp success {}, lift {}, mean length {:.0}, table touches {:.1}",
                    v.step,
                    output::grasp(&e),
                    output::lift(&e),
                    e.mean_episode_length,
                    e.mean_table_touches
                ));
            }
            Some(Body::Screened(v)) => {
                let e = v.evaluation.unwrap_or_default();
                self.last_success = format!("screened {}", percent(e.lift_success_rate));
                if v.kept {
                    self.say(format!(
                        "update {}: screening lift {}, grasp {}: kept",
                        v.step,
                        output::lift(&e),
                        output::grasp(&e)
                    ));
                }
            }
            Some(Body::Tested(t)) => self.say(tested_line(t)),
            Some(Body::StoppedEarly(s)) => {
                self.bar.set_length(s.step);
                self.say(output::stopped_early(s));
            }
            Some(Body::Checkpoint(c)) if c.kind == "best" => {
                self.say(format!("best: the checkpoint of update {}", c.step))
            }
            Some(Body::Checkpoint(_)) | None => {}
            Some(Body::Held(h)) => {
                self.bar.set_message("held");
                self.say(format!(
                    "held at update {} (its run is saved): it waits until `ciql release {}`",
                    h.step, self.id
                ));
            }
            Some(Body::Unreadable(u)) => {
                self.say(format!("event {} cannot be read: {}", event.seq, u.reason))
            }
            Some(Body::Released(_)) => {
                self.bar.set_message("queued");
                self.say("released: back in the queue".to_owned());
            }
            Some(Body::Finished(f)) => return Some(self.finished(f)),
        }
        None
    }

    fn progress(&mut self, p: &pb::JobProgress) {
        self.bar.set_length(p.updates);
        self.bar.set_position(p.step);
        let l = p.losses.unwrap_or_default();
        let line = format!(
            "critic {:.3} actor {:.3} | Q {:.1}/{:.1} r {:.2}/{:.2} log std {:.2} (expert/agent) | {:.0} updates/s, {} left | success {}",
            l.critic_loss,
            l.actor_loss,
            l.q_expert,
            l.q_agent,
            l.reward_expert,
            l.reward_agent,
            l.log_std,
            p.updates_per_sec,
            output::duration(p.eta_s),
            self.last_success
        );
        // Without a terminal, one line per tenth of the budget.
        let tenth = 10 * p.step / p.updates.max(1);
        if self.bar.is_hidden() && self.reported_tenth != Some(tenth) {
            self.reported_tenth = Some(tenth);
            self.say(format!("job {} update {}/{}: {line}", self.id, p.step, p.updates));
        }
        self.bar.set_message(line);
    }

    fn finished(&self, f: &pb::JobFinished) -> ExitCode {
        self.bar.finish_and_clear();
        if !self.json {
            let policy =
                if f.policy_id > 0 { format!("; policy {}", f.policy_id) } else { String::new() };
            let why = if f.message.is_empty() { String::new() } else { format!(": {}", f.message) };
            println!("job {} {}{why}{policy}", self.id, state_name(f.state));
        }
        if f.state == i32::from(pb::JobState::Succeeded) {
            ExitCode::SUCCESS
        } else {
            ExitCode::FAILURE
        }
    }
}

/// An attempt's start: where and how it runs, or that it resumed (None: nothing to say).
fn started_line(s: &pb::JobStarted) -> Option<String> {
    let on = if s.worker.is_empty() { String::new() } else { format!(" on {}", s.worker) };
    let how = if s.precision.is_empty() {
        on
    } else {
        format!(
            "{on} ({}, {} libtorch threads{})",
            s.precision,
            s.threads,
            if s.overlap { ", env beside the update" } else { "" }
        )
    };
    if s.resumed_from_step > 0 {
        Some(format!("attempt {}: resumed from update {}{how}", s.attempt, s.resumed_from_step))
    } else {
        (!how.is_empty()).then(|| format!("attempt {}: started{how}", s.attempt))
    }
}

fn tested_line(t: &pb::JobTested) -> String {
    let e = t.evaluation.unwrap_or_default();
    let seeds: Vec<String> = t.seeds.iter().map(|s| percent(s.grasp_success_rate)).collect();
    format!(
        "re-test of update {}{}: grasp {}, lift {}, mean length {:.0}, table touches {:.1} (grasp per test seed: {})",
        t.step,
        if t.last { " (last)" } else { "" },
        output::grasp(&e),
        output::lift(&e),
        e.mean_episode_length,
        e.mean_table_touches,
        seeds.join(", ")
    )
}

/// Follows job `id` until it ends, reconnecting (from the last event seen) if the server
/// goes away for a while. Ctrl-C detaches.
pub async fn watch(conn: &Conn, id: i64) -> anyhow::Result<ExitCode> {
    let view = std::cell::RefCell::new(View::new(id, conn.json));
    let last_seq = std::cell::Cell::new(0i64);
    let open = || {
        let request = conn.request(pb::WatchJobRequest { id, after_seq: last_seq.get() });
        async move { Ok(client(conn).watch(request?).await?.into_inner()) }
    };
    let handle = |event: pb::JobEvent| {
        if event.seq > 0 {
            last_seq.set(event.seq);
        }
        view.borrow_mut().event(&event)
    };
    let lost = |s: &tonic::Status| {
        view.borrow().say(format!(
            "connection to ciqld lost ({}); reconnecting from event {}",
            s.message(),
            last_seq.get()
        ))
    };
    let detached = || {
        view.borrow().bar.abandon();
        eprintln!("detached from job {id}; it keeps running (ciql watch {id} follows it again)");
    };
    super::follow(open, handle, lost, detached).await
}
