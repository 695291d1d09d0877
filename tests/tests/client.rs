//! Every `ciql` command against a real ciqld: the terminal side of the service.
use std::path::Path;
use std::process::{Output, Stdio};
use std::time::Duration;

use ciql_tests::{Server, command, generate, stdout};
use serde_json::Value;

fn json(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "ciql failed: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        stdout(out)
    );
    serde_json::from_str(stdout(out).trim())
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", stdout(out)))
}

fn last_json_line(out: &Output) -> Value {
    let text = stdout(out);
    serde_json::from_str(text.lines().last().expect("output")).unwrap()
}

/// An MP4 file of `bytes` bytes (its first box is `ftyp`).
fn is_mp4(path: &Path, bytes: u64) -> bool {
    std::fs::read(path).is_ok_and(|b| b.len() as u64 == bytes && b.get(4..8) == Some(b"ftyp"))
}

fn is_png(path: &Path) -> bool {
    std::fs::read(path).is_ok_and(|b| b.len() > 1000 && b.starts_with(b"\x89PNG\r\n\x1a\n"))
}

const QUICK: [&str; 16] = [
    "--batch",
    "32",
    "--hidden",
    "64,64",
    "--warmup",
    "200",
    "--screen-every",
    "0",
    "--test-episodes",
    "2",
    "--test-seeds",
    "1",
    "--test-horizon",
    "40",
    "--report-every",
    "50",
];

#[test]
fn every_command_works_against_a_real_server() {
    let dir = tempfile::tempdir().unwrap();
    let file = generate(&dir.path().join("demos"), "better", 2, 11);
    let server = Server::start(&dir.path().join("data"), &[]);
    let ciql = |args: &[&str]| server.ciql(args);

    // Demonstrations generated on the server, and a file uploaded.
    let better =
        json(&ciql(&["demos", "generate", "--quality", "better", "--count", "2", "--json"]));
    assert_eq!(
        (better["trajectories"].as_u64(), better["format"].as_str(), better["labelled"].as_bool()),
        (Some(2), Some("generated"), Some(true))
    );
    let worse = json(&ciql(&[
        "demos",
        "generate",
        "--quality",
        "worse",
        "--count",
        "1",
        "--seed",
        "4",
        "--json",
    ]));
    let uploaded = json(&ciql(&["upload", file.to_str().unwrap(), "--json"]));
    assert_eq!(uploaded[0]["dataset"]["name"], "better_2");
    assert_eq!(uploaded[0]["existing"], false);
    let again = ciql(&["upload", file.to_str().unwrap(), "--name", "same-again"]);
    assert!(stdout(&again).contains("already stored as dataset"), "{}", stdout(&again));
    let not_hdf5 = dir.path().join("notes.txt");
    std::fs::write(&not_hdf5, "hello").unwrap();
    let refused = ciql(&["upload", not_hdf5.to_str().unwrap()]);
    assert!(
        !refused.status.success()
            && String::from_utf8_lossy(&refused.stderr).contains("is not an HDF5 file")
    );

    // Datasets.
    let (b, w, u) = (
        better["id"].to_string(),
        worse["id"].to_string(),
        uploaded[0]["dataset"]["id"].to_string(),
    );
    let list = json(&ciql(&["datasets", "list", "--json"]));
    assert_eq!(list.as_array().unwrap().len(), 3);
    let table = stdout(&ciql(&["datasets", "list"]));
    assert!(table.contains("TRAJECTORIES") && table.contains("better_2"), "{table}");
    let shown = stdout(&ciql(&["datasets", "show", "better_2"]));
    assert!(shown.contains("trajectories 2") && shown.contains("sha256"), "{shown}");
    let mix = json(&ciql(&["datasets", "combine", "--name", "bw", &b, &w, "--json"]));
    assert_eq!(mix["trajectories"], 3);
    let m = mix["id"].to_string();

    // Replays of recorded trajectories, one video each, streamed to files.
    let replays = dir.path().join("replays");
    let replay = |which: &str| {
        let out = replays.to_str().unwrap();
        ciql(&["datasets", "show", &m, "--video", out, "--trajectories", which, "--json"])
    };
    let replayed = json(&replay("0,1"));
    let videos = replayed["videos"].as_array().unwrap();
    assert_eq!(videos.len(), 2, "{replayed}");
    for (i, v) in videos.iter().enumerate() {
        let path = replays.join(format!("trajectory-{i:03}.mp4"));
        assert_eq!(v["path"], path.to_str().unwrap());
        // One frame per transition of a Better demonstration (100 to 150 actions).
        assert!((100..=150).contains(&v["frames"].as_u64().unwrap()), "{v}");
        assert!(v["mean_confidence"].as_f64().is_some_and(|w| (0.0..=1.0).contains(&w)), "{v}");
        assert!(is_mp4(&path, v["bytes"].as_u64().unwrap()), "{}", path.display());
    }
    let past = replay("0,7");
    assert!(!past.status.success());
    assert!(
        String::from_utf8_lossy(&past.stderr)
            .contains("trajectories[1]: 7 is past the dataset's 3 trajectories"),
        "{}",
        String::from_utf8_lossy(&past.stderr)
    );

    // Score, with plots.
    let plots = dir.path().join("plots");
    let score = json(&ciql(&["score", &m, "--plot", plots.to_str().unwrap(), "--json"]));
    assert!(score["roc_auc"].as_f64().is_some_and(|a| a > 0.5), "{score}");
    assert!(
        is_png(&plots.join("confidence_histogram.png"))
            && is_png(&plots.join("confidence_trajectories.png"))
    );
    let text = stdout(&ciql(&["score", &m, "--theta-n", "45"]));
    assert!(text.contains("alpha (mean confidence)") && text.contains("theta_n 45"), "{text}");
    let bad = ciql(&["score", &m, "--theta-n", "0"]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("InvalidArgument: params.theta_n_deg"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );

    // Train and watch to the end.
    let mut args = vec![
        "train",
        "--algorithm",
        "ciql-a",
        "--dataset",
        &m,
        "--updates",
        "200",
        "--watch",
        "--json",
    ];
    args.extend(QUICK);
    let trained = ciql(&args);
    assert!(trained.status.success(), "{}", String::from_utf8_lossy(&trained.stderr));
    let end = last_json_line(&trained);
    assert_eq!(
        (end["type"].as_str(), end["body"]["state"].as_str()),
        (Some("finished"), Some("succeeded")),
        "{end}"
    );
    let policy = end["body"]["policy_id"].to_string();
    let job = end["job_id"].to_string();
    let jobs = json(&ciql(&["jobs", "--json"]));
    assert_eq!(jobs[0]["state"], "succeeded");
    assert_eq!(json(&ciql(&["job", &job, "--json"]))["step"], 200);
    assert!(stdout(&ciql(&["jobs", "--state", "succeeded"])).contains("ciql-a"));
    // Learning curves of the job, then of the listed jobs; under --json stdout stays JSON.
    let curves = dir.path().join("curves.png");
    let shown = json(&ciql(&["job", &job, "--plot", curves.to_str().unwrap(), "--json"]));
    assert_eq!(shown["step"], 200);
    assert!(is_png(&curves));
    let listed = dir.path().join("jobs.png");
    assert!(stdout(&ciql(&["jobs", "--plot", listed.to_str().unwrap()])).contains("wrote"));
    assert!(is_png(&listed));

    // Policies, actions, rewards, evaluation.
    let policies = json(&ciql(&["policies", "--json"]));
    assert_eq!(policies[0]["id"].to_string(), policy);
    assert!(stdout(&ciql(&["policies"])).contains("ciql-a"));
    let obs: Vec<String> =
        (0..50).map(|i| format!("{:.3}", (f64::from(i) * 0.37).sin() * 0.3)).collect();
    let act = json(&ciql(&["act", &policy, "--obs", &obs.join(","), "--json"]));
    assert_eq!(act["actions"][0].as_array().unwrap().len(), 7);
    let rows = dir.path().join("obs.txt");
    std::fs::write(&rows, format!("{}\n{}\n", obs.join(" "), obs.join(" "))).unwrap();
    let two = stdout(&ciql(&["act", &policy, "--obs-file", rows.to_str().unwrap()]));
    assert_eq!(two.lines().count(), 2, "{two}");
    let figure = dir.path().join("alignment.png");
    let reward = json(&ciql(&[
        "reward",
        &policy,
        "--dataset",
        &m,
        "--plot",
        figure.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(reward["trajectories"].as_array().unwrap().len(), 3);
    assert!(is_png(&figure));
    let eval = json(&ciql(&["eval", &policy, "--episodes", "2", "--horizon", "30", "--json"]));
    assert_eq!(eval["evaluation"]["episodes"], 2);
    // The same episodes recorded: rendered on the server, streamed here.
    let rollouts = dir.path().join("rollouts");
    let recorded = json(&ciql(&[
        "eval",
        &policy,
        "--episodes",
        "2",
        "--horizon",
        "30",
        "--video",
        rollouts.to_str().unwrap(),
        "--camera",
        "frontview",
        "--camera",
        "sideview",
        "--json",
    ]));
    assert_eq!(recorded["evaluation"], eval["evaluation"]);
    let videos = recorded["videos"].as_array().unwrap();
    assert_eq!(videos.len(), 2, "{recorded}");
    for (i, v) in videos.iter().enumerate() {
        let frames = v["frames"].as_u64().unwrap();
        assert!(frames == 30 || (v["lifted"] == true && frames < 30), "{v}");
        // Two views side by side above the caption band.
        assert_eq!((v["width"].as_u64(), v["height"].as_u64()), (Some(768), Some(352)), "{v}");
        let path = rollouts.join(format!("episode-{i:03}.mp4"));
        assert!(is_mp4(&path, v["bytes"].as_u64().unwrap()), "{}", path.display());
    }

    // Exported as files that run without ciqld; an existing folder is refused, nothing
    // half written stays behind a refused format.
    let exported = dir.path().join("exported");
    let files = json(&ciql(&[
        "policies",
        "export",
        &policy,
        "--reward",
        "--out",
        exported.to_str().unwrap(),
        "--json",
    ]));
    let names: Vec<&str> =
        files["files"].as_array().unwrap().iter().map(|f| f["name"].as_str().unwrap()).collect();
    for name in ["actor.onnx", "actor_sampled.onnx", "critic.onnx", "policy.json"] {
        assert!(names.contains(&name) && exported.join(name).exists(), "{files}");
    }
    let again = ciql(&["policies", "export", &policy, "--out", exported.to_str().unwrap()]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("exists"), "{again:?}");
    let other = dir.path().join("other");
    let refused = ciql(&[
        "policies",
        "export",
        &policy,
        "--format",
        "tflite",
        "--out",
        other.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&refused.stderr).contains("format"), "{refused:?}");
    assert!(!other.exists() && !dir.path().join("other.partial").exists());

    // A long job cancelled, then watched to its end.
    let mut args =
        vec!["train", "--algorithm", "iq-learn", "--dataset", &u, "--updates", "1000000", "--json"];
    args.extend(QUICK);
    let queued = json(&ciql(&args));
    let long = queued[0]["id"].to_string();
    // On hold (at once, or at its next update with its run saved), then released.
    assert_eq!(json(&ciql(&["hold", &long, "--json"]))["held"], true);
    let waited = std::time::Instant::now();
    while json(&ciql(&["job", &long, "--json"]))["state"] != "queued" {
        assert!(waited.elapsed() < Duration::from_secs(30), "the held job never left running");
        std::thread::sleep(Duration::from_millis(100));
    }
    let listed = stdout(&ciql(&["jobs", "--state", "queued"]));
    assert!(listed.lines().any(|l| l.split_whitespace().nth(2) == Some("held")), "{listed}");
    let released = stdout(&ciql(&["release", &long]));
    assert!(released.contains(&format!("job {long} released")), "{released}");
    let not_held = ciql(&["release", &long]);
    assert!(!not_held.status.success());
    assert!(String::from_utf8_lossy(&not_held.stderr).contains("is not on hold"), "{not_held:?}");
    let cancelled = json(&ciql(&["cancel", &long, "--json"]));
    assert!(
        cancelled["cancel_requested"].as_bool().unwrap() || cancelled["state"] == "cancelled",
        "{cancelled}"
    );
    let watched = ciql(&["watch", &long, "--json"]);
    assert!(!watched.status.success(), "a cancelled job's watch exits non-zero");
    assert_eq!(last_json_line(&watched)["body"]["state"], "cancelled");

    // Delete.
    assert!(stdout(&ciql(&["datasets", "delete", &u])).contains(&format!("deleted dataset {u}")));
}

#[test]
fn ctrl_c_detaches_from_watch_and_the_job_keeps_running() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let d =
        json(&server.ciql(&["demos", "generate", "--quality", "better", "--count", "1", "--json"]));
    let dataset = d["id"].to_string();
    let mut args = vec![
        "train",
        "--algorithm",
        "ciql-a",
        "--dataset",
        &dataset,
        "--updates",
        "1000000",
        "--json",
    ];
    args.extend(QUICK);
    let job = json(&server.ciql(&args))[0]["id"].to_string();
    let mut watch = command("ciql")
        .args(["--addr", &server.url, "watch", &job, "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Once it has printed the job's snapshot it is following the stream, and it listens for
    // Ctrl-C from before its first message: interrupt it then.
    let stdout = watch.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let drain = std::thread::spawn(move || {
        let mut lines = std::io::BufRead::lines(std::io::BufReader::new(stdout));
        let _ = tx.send(lines.next());
        lines.count()
    });
    let first = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("ciql watch printed nothing")
        .expect("a line")
        .unwrap();
    assert!(first.contains("\"snapshot\""), "{first}");
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(watch.id() as libc::pid_t, libc::SIGINT) }, 0);
    let out = watch.wait_with_output().unwrap();
    drain.join().unwrap();
    assert!(out.status.success(), "{out:?}");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("detached"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let state = json(&server.ciql(&["job", &job, "--json"]))["state"].clone();
    assert!(state == "running" || state == "queued", "{state}");
    assert!(server.ciql(&["cancel", &job]).status.success());
}
