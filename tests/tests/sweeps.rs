//! A small sweep end to end: created and watched with `ciql sweep`, every job run by the
//! scheduler, reported as the paper's tables with figures, alone and with a later sweep
//! that extends it; bad grids and sweeps run otherwise refused by field.
use ciql_proto::v1 as pb;
use ciql_tests::grpc::{Clients, quick_settings};
use ciql_tests::{Server, stdout};
use serde_json::Value;
use tonic::Code;

fn json(out: &std::process::Output) -> Value {
    assert!(
        out.status.success(),
        "ciql failed: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        stdout(out)
    );
    serde_json::from_str(stdout(out).lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", stdout(out)))
}

#[tokio::test]
async fn a_small_sweep_runs_every_job_and_reports_the_tables_and_figures() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(&dir.path().join("data"), &[]);
    let d = json(&server.ciql(&[
        "demos",
        "generate",
        "--quality",
        "worse",
        "--count",
        "2",
        "--seed",
        "3",
        "--json",
    ]));
    let dataset = d["id"].to_string();

    // Refused grids name their field.
    let mut c = Clients::new(server.channel().await, None);
    let mut sweeps = pb::sweeps_client::SweepsClient::new(server.channel().await);
    let bad = |algorithms: Vec<&str>, thetas: Vec<f64>| pb::CreateSweepRequest {
        name: "bad".into(),
        algorithms: algorithms.into_iter().map(str::to_owned).collect(),
        dataset_ids: vec![d["id"].as_i64().unwrap()],
        theta_n_deg: thetas,
        settings: Some(quick_settings(10)),
        ..Default::default()
    };
    let e = sweeps.create(bad(vec!["ciql-a", "bc"], vec![])).await.unwrap_err();
    assert_eq!(
        (e.code(), e.message().starts_with("algorithms[1]")),
        (Code::InvalidArgument, true),
        "{e:?}"
    );
    let e = sweeps.create(bad(vec!["ciql-a"], vec![45.0, 0.0])).await.unwrap_err();
    assert_eq!(
        (e.code(), e.message().starts_with("theta_n_deg[1]")),
        (Code::InvalidArgument, true),
        "{e:?}"
    );
    assert!(
        c.jobs.list(pb::ListJobsRequest::default()).await.unwrap().into_inner().jobs.is_empty(),
        "a refused sweep queues nothing"
    );

    // 2 algorithms x 1 dataset x 2 angles x 1 seed = 4 jobs, watched to the end.
    let tiny = [
        "--updates",
        "100",
        "--batch",
        "32",
        "--hidden",
        "32,32",
        "--warmup",
        "150",
        "--screen-every",
        "0",
        "--test-episodes",
        "2",
        "--test-seeds",
        "1",
        "--test-horizon",
        "30",
        "--watch",
    ];
    let grid = [
        "sweep",
        "create",
        "--name",
        "small",
        "--algorithms",
        "iq-learn,ciql-a",
        "--datasets",
        &dataset,
        "--theta-n",
        "30,60",
    ];
    let created = server.ciql(&[&grid[..], &tiny].concat());
    assert!(
        created.status.success(),
        "{}\n{}",
        stdout(&created),
        String::from_utf8_lossy(&created.stderr)
    );
    assert!(stdout(&created).contains("4 succeeded"), "{}", stdout(&created));
    let listed = json(&server.ciql(&["sweep", "list", "--json"]));
    let id = listed[0]["id"].to_string();
    let shown = json(&server.ciql(&["sweep", "show", &id, "--json"]));
    assert_eq!(shown["jobs"].as_array().unwrap().len(), 4);
    // Each job's served checkpoint with its re-test (here the last, 1 seed x 2 episodes).
    assert!(
        shown["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .all(|j| j["best_tested"]["episodes"] == 2 && j["best_step"] == 100),
        "{shown}"
    );
    assert!(shown["finished"].as_bool().unwrap());

    let out = dir.path().join("report");
    let report =
        json(&server.ciql(&["sweep", "report", &id, "--out", out.to_str().unwrap(), "--json"]));
    assert_eq!(report["algorithms"], serde_json::json!(["iq-learn", "ciql-a"]));
    assert_eq!(
        (report["jobs_counted"].as_u64(), report["jobs_left_out"].as_u64()),
        (Some(4), Some(0))
    );
    let by_theta = report["success_by_theta"].as_array().unwrap();
    assert_eq!(
        by_theta.iter().map(|r| r["key"].as_str().unwrap()).collect::<Vec<_>>(),
        ["30", "60"]
    );
    assert!(by_theta.iter().all(|r| r["cells"].as_array().unwrap().iter().all(|c| c["n"] == 1)));
    assert_eq!(report["success_by_dataset"][0]["key"], d["name"]);
    for s in report["algorithms_summary"].as_array().unwrap() {
        assert_eq!(s["grasp_success"]["n"], 2, "{s}");
        assert!(s["completion_steps"]["mean"].as_f64().unwrap() > 0.0);
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Table I") && md.contains("| iq-learn | ciql-a |"), "{md}");
    for png in ["success_vs_theta.png", "alignment.png", "curves_by_cell.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{png}");
    }

    // A later sweep with the same settings extends the study: one report over both.
    let more = ["sweep", "create", "--name", "more", "--algorithms", "ciql-a", "--datasets"];
    let more = server.ciql(&[&more[..], &[&dataset, "--seeds", "1"], &tiny].concat());
    assert!(more.status.success(), "{}", String::from_utf8_lossy(&more.stderr));
    let more_id = json(&server.ciql(&["sweep", "list", "--json"]))[0]["id"].to_string();
    assert_ne!(more_id, id);
    let both = json(&server.ciql(&["sweep", "report", &id, &more_id, "--json"]));
    assert_eq!(
        both["sweep_ids"],
        serde_json::json!([id.parse::<i64>().unwrap(), more_id.parse::<i64>().unwrap()])
    );
    assert_eq!(both["jobs_counted"].as_u64(), Some(5));
    let cells = &both["success_by_dataset"][0]["cells"];
    assert_eq!((cells[0]["n"].as_u64(), cells[1]["n"].as_u64()), (Some(1), Some(2)), "{both}");
    assert!(
        both["markdown"]
            .as_str()
            .unwrap()
            .starts_with(&format!("# Sweeps {id} (small), {more_id} (more)"))
    );
    let twice = server.ciql(&["sweep", "report", &id, &id]);
    assert!(!twice.status.success());
    assert!(
        String::from_utf8_lossy(&twice.stderr)
            .contains(&format!("ids[1]: sweep {id} is named twice")),
        "{}",
        String::from_utf8_lossy(&twice.stderr)
    );

    // A second sweep held, released and cancelled as a whole.
    let long = json(&server.ciql(&[
        "sweep",
        "create",
        "--name",
        "long",
        "--algorithms",
        "ciql-a",
        "--datasets",
        &dataset,
        "--seeds",
        "0,1",
        "--updates",
        "1000000",
        "--json",
    ]));
    let long_id = long["id"].to_string();
    // Running, a job reports its rate, and the sweep the time its updates left take.
    let waited = std::time::Instant::now();
    let running = loop {
        let s = json(&server.ciql(&["sweep", "show", &long_id, "--json"]));
        if s["updates_per_sec"].is_f64() {
            break s;
        }
        assert!(waited.elapsed().as_secs() < 120, "no job of the sweep reported a rate: {s}");
        std::thread::sleep(std::time::Duration::from_millis(200));
    };
    let rate = running["updates_per_sec"].as_f64().unwrap();
    let left = running["updates_left"].as_u64().unwrap();
    let steps: u64 =
        running["jobs"].as_array().unwrap().iter().map(|j| j["step"].as_u64().unwrap()).sum();
    assert_eq!(left, 2_000_000 - steps, "{running}");
    let eta = running["eta_s"].as_f64().unwrap();
    assert!(rate > 0.0 && (eta - left as f64 / rate).abs() <= 1e-6 * eta, "{running}");
    let job_rates: f64 = running["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|j| j["updates_per_sec"].as_f64())
        .sum();
    assert!(
        (job_rates - rate).abs() <= 1e-9 * rate,
        "the sweep's rate is its running jobs': {running}"
    );
    let shown = stdout(&server.ciql(&["sweep", "show", &long_id]));
    assert!(
        shown.contains("updates left: ") && shown.contains("/s, the running jobs' rate"),
        "{shown}"
    );
    // Held as a whole: every job on hold (a running one stops at its next update with its
    // run saved); held again, nothing changes; released, none is held.
    let held = json(&server.ciql(&["sweep", "hold", &long_id, "--json"]));
    assert_eq!(held["held"].as_u64(), Some(2), "{held}");
    assert!(held["jobs"].as_array().unwrap().iter().all(|j| j["held"] == true), "{held}");
    let shown = stdout(&server.ciql(&["sweep", "show", &long_id]));
    assert!(shown.contains("(2 held)"), "{shown}");
    let again = json(&server.ciql(&["sweep", "hold", &long_id, "--json"]));
    assert_eq!(again["held"].as_u64(), Some(2), "{again}");
    let released = json(&server.ciql(&["sweep", "release", &long_id, "--json"]));
    assert_eq!(released["held"].as_u64(), Some(0), "{released}");
    assert!(released["jobs"].as_array().unwrap().iter().all(|j| j["held"] == false));
    let unknown = server.ciql(&["sweep", "hold", "999999"]);
    assert!(!unknown.status.success());
    let e = String::from_utf8_lossy(&unknown.stderr);
    assert!(e.contains("sweep 999999"), "{e}");
    let cancelled = json(&server.ciql(&["sweep", "cancel", &long_id, "--json"]));
    assert_eq!(cancelled["jobs"].as_array().unwrap().len(), 2);
    let watched = server.ciql(&["sweep", "watch", &long_id]);
    assert!(!watched.status.success(), "a cancelled sweep's watch exits non-zero");
    assert!(stdout(&watched).contains("2 cancelled"), "{}", stdout(&watched));
    // Its settings are not the first sweep's: one report of both is refused, naming them.
    let e = sweeps
        .report(pb::ReportSweepsRequest {
            ids: vec![id.parse().unwrap(), long_id.parse().unwrap()],
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(
        e.message().starts_with("ids[1]: sweep ")
            && e.message().contains("updates (100 against 1000000)"),
        "{e:?}"
    );
    let e = sweeps.report(pb::ReportSweepsRequest { ids: vec![] }).await.unwrap_err();
    assert_eq!(
        (e.code(), e.message().starts_with("ids: 0 is outside")),
        (Code::InvalidArgument, true),
        "{e:?}"
    );
}
