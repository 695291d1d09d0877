//! Command-line surface and linkage of the two binaries.
use ciql_tests::{bin, checkout, generate, run, stdout};

#[test]
fn ciqld_help_describes_every_subcommand_and_flag() {
    let top = stdout(&run("ciqld", &["--help"]));
    for command in ["serve", "env", "train", "eval", "frame", "demos", "bench"] {
        assert!(top.contains(command), "{command} missing from:\n{top}");
    }
    for (args, flags) in [
        (&["env", "parity", "--help"][..], &["--obs", "--sim", "--json"][..]),
        (&["bench", "env", "--help"], &["--env", "--steps", "--threads", "--json"]),
        (
            &["bench", "update", "--help"],
            &["--batch", "--hidden", "--threads", "--precision", "--device", "--json"],
        ),
        (
            &["bench", "train", "--help"],
            &["--demos", "--updates", "--precision", "--no-overlap", "--threads", "--json"],
        ),
        (
            &["train", "--help"],
            &[
                "--algorithm",
                "--demos",
                "--updates",
                "--seed",
                "--device",
                "--out",
                "--resume",
                "--preset",
                "--critic-lr",
                "--actor-lr",
                "--alpha-ent",
                "--twin-critic",
                "--precision",
                "--no-overlap",
                "--threads",
            ],
        ),
        (
            &["eval", "--help"],
            &[
                "--checkpoint",
                "--episodes",
                "--seed",
                "--horizon",
                "--device",
                "--video",
                "--camera",
                "--json",
            ],
        ),
        (&["frame", "--help"], &["--video", "--at", "--out"]),
        (&["demos", "generate", "--help"], &["--quality", "--count", "--seed", "--out"]),
        (&["demos", "score", "--help"], &["--demos", "--theta-n", "--mu", "--actuator"]),
        (
            &["bench", "serve", "--help"],
            &["--callers", "--connections", "--seconds", "--checkpoint", "--json"],
        ),
    ] {
        let help = stdout(&run("ciqld", args));
        for flag in flags {
            assert!(help.contains(flag), "ciqld {args:?}: {flag} missing from:\n{help}");
        }
    }
    let serve = stdout(&run("ciqld", &["serve", "--help"]));
    for flag in [
        "--addr",
        "--data-dir",
        "--token",
        "--token-file",
        "--tls-cert",
        "--tls-key",
        "--max-message-bytes",
        "--max-upload-bytes",
        "--max-trajectory-length",
        "--max-concurrent-jobs",
        "--max-queued-jobs",
        "CIQL_LISTEN",
        "CIQL_DATA_DIR",
        "CIQL_TOKEN",
    ] {
        assert!(serve.contains(flag), "{flag} missing from:\n{serve}");
    }
}

#[test]
fn ciql_help_describes_every_command_and_flag() {
    let top = stdout(&run("ciql", &["--help"]));
    for word in [
        "health",
        "info",
        "upload",
        "datasets",
        "score",
        "train",
        "jobs",
        "job",
        "watch",
        "cancel",
        "policies",
        "act",
        "reward",
        "eval",
        "demos",
        "sweep",
        "--addr",
        "--token",
        "--ca-cert",
        "--json",
        "CIQL_ADDR",
        "CIQL_TOKEN",
    ] {
        assert!(top.contains(word), "{word} missing from:\n{top}");
    }
    for (args, flags) in [
        (&["health", "--help"][..], &["--service"][..]),
        (&["upload", "--help"], &["--name", "--env", "--description"]),
        (&["datasets", "--help"], &["list", "show", "delete", "combine"]),
        (&["datasets", "combine", "--help"], &["--name", "--total", "--seed"]),
        (
            &["score", "--help"],
            &["--theta-n", "--mu", "--epsilon", "--actuator", "--plot", "--weights"],
        ),
        (
            &["train", "--help"],
            &[
                "--algorithm",
                "--dataset",
                "--seeds",
                "--updates",
                "--preset",
                "--batch",
                "--hidden",
                "--screen-every",
                "--keep-top",
                "--test-seeds",
                "--warmup-policy",
                "--watch",
                "--device",
                "--precision",
                "--no-overlap",
            ],
        ),
        (&["jobs", "--help"], &["--state", "--algorithm", "--dataset", "--limit", "--plot"]),
        (&["job", "--help"], &["--plot"]),
        (&["act", "--help"], &["--obs", "--obs-file", "--checkpoint", "--sample"]),
        (&["reward", "--help"], &["--dataset", "--plot"]),
        (&["eval", "--help"], &["--episodes", "--seed", "--horizon", "--video", "--camera"]),
        (&["datasets", "show", "--help"], &["--video", "--trajectories", "--camera"]),
        (&["demos", "generate", "--help"], &["--quality", "--count", "--seed", "--name"]),
        (&["sweep", "--help"], &["create", "list", "show", "watch", "cancel", "report"]),
        (
            &["sweep", "create", "--help"],
            &[
                "--algorithms",
                "--datasets",
                "--theta-n",
                "--seeds",
                "--updates",
                "--watch",
                "--precision",
                "--no-overlap",
            ],
        ),
        (&["sweep", "report", "--help"], &["--out"]),
    ] {
        let help = stdout(&run("ciql", args));
        for flag in flags {
            assert!(help.contains(flag), "ciql {args:?}: {flag} missing from:\n{help}");
        }
    }
}

#[test]
fn ciqld_trains_from_files_and_evaluates_the_checkpoint_it_wrote() {
    let dir = tempfile::tempdir().unwrap();
    let demos = generate(&dir.path().join("demos"), "better", 2, 3);
    let out = dir.path().join("run");
    let train = run(
        "ciqld",
        &[
            "train",
            "--algorithm",
            "ciql-a",
            "--demos",
            demos.to_str().unwrap(),
            "--updates",
            "60",
            "--warmup",
            "100",
            "--batch",
            "16",
            "--screen-every",
            "0",
            "--test-episodes",
            "1",
            "--test-seeds",
            "1",
            "--threads",
            "1",
            "--preset",
            "iq-learn",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    assert!(train.status.success(), "{train:?}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["config"]["learner"]["critic_lr"], 3e-4, "the iq-learn preset's critic lr");
    let last = out.join("last");
    let eval = |seed: &str| {
        let o = run(
            "ciqld",
            &[
                "eval",
                "--checkpoint",
                last.to_str().unwrap(),
                "--episodes",
                "2",
                "--horizon",
                "30",
                "--seed",
                seed,
                "--json",
            ],
        );
        assert!(o.status.success(), "{o:?}");
        serde_json::from_str::<serde_json::Value>(&stdout(&o)).unwrap()
    };
    let first = eval("7");
    assert_eq!(first["updates"], 60);
    assert_eq!(first["evaluation"]["episodes"], 2);
    let length = first["evaluation"]["mean_episode_length"].as_f64().unwrap();
    assert!(length > 0.0 && length <= 30.0, "{first}");
    // Every success rate comes with its episode count and 95% Wilson interval: over 2
    // episodes, 0, 1 or 2 successes give [0, 0.658], [0.095, 0.905] or [0.342, 1].
    assert_eq!(first["episodes"], 2);
    for (rate, ci) in [("grasp_success_rate", "grasp_ci95"), ("lift_success_rate", "lift_ci95")] {
        let p = first[rate].as_f64().unwrap();
        let [low, high] = [0, 1].map(|i| first[ci][i].as_f64().unwrap());
        let want = match (p * 2.0).round() as u32 {
            0 => (0.0, 0.657_619_772_493_346_9),
            1 => (0.094_531_205_734_230_74, 0.905_468_794_265_769_3),
            _ => (0.342_380_227_506_653, 1.0),
        };
        assert!(
            (low - want.0).abs() < 1e-9 && (high - want.1).abs() < 1e-9,
            "{rate} {p}: [{low}, {high}]"
        );
    }
    // Deterministic actions from the same seeds: the same episodes.
    assert_eq!(first["evaluation"], eval("7")["evaluation"]);
    let missing =
        run("ciqld", &["eval", "--checkpoint", dir.path().join("nothing").to_str().unwrap()]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("nothing"), "{missing:?}");
}

/// `ldd` of a binary: (library name, resolved path) for each dependency.
fn linked(name: &str) -> Vec<(String, String)> {
    // cargo and nextest put the build scripts' link folders on LD_LIBRARY_PATH for tests;
    // what matters is how the binary resolves on its own, so drop it.
    let out = std::process::Command::new("ldd")
        .arg(bin(name))
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .expect("ldd");
    assert!(out.status.success(), "ldd {name}: {out:?}");
    stdout(&out)
        .lines()
        .filter_map(|line| {
            let (lib, rest) = line.trim().split_once(" => ")?;
            Some((lib.to_owned(), rest.split(" (").next().unwrap_or("").to_owned()))
        })
        .collect()
}

#[test]
fn ciqld_finds_libtorch_and_mujoco_inside_the_checkout_without_ld_library_path() {
    let deps = checkout().join(".deps");
    let libs = linked("ciqld");
    for wanted in ["libtorch_cpu.so", "libmujoco.so.3.17.0"] {
        let (_, path) = libs
            .iter()
            .find(|(lib, _)| lib == wanted)
            .unwrap_or_else(|| panic!("{wanted} not linked: {libs:?}"));
        let resolved =
            std::fs::canonicalize(path).unwrap_or_else(|e| panic!("{wanted} => {path}: {e}"));
        assert!(
            resolved.starts_with(std::fs::canonicalize(&deps).unwrap()),
            "{wanted} resolved to {path}"
        );
    }
    assert!(libs.iter().all(|(_, path)| path != "not found"), "unresolved: {libs:?}");
}

#[test]
fn ciql_links_neither_libtorch_nor_mujoco() {
    let libs = linked("ciql");
    let heavy: Vec<_> = libs
        .iter()
        .filter(|(lib, _)| lib.contains("torch") || lib.contains("mujoco") || lib.contains("c10"))
        .collect();
    assert!(heavy.is_empty(), "ciql links {heavy:?}");
}

/// Whether this machine's CPU reports AMX-BF16 or AVX512-BF16 (its /proc/cpuinfo flags).
fn cpu_has_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|info| {
        info.lines()
            .filter(|l| l.starts_with("flags"))
            .any(|l| l.split_whitespace().any(|f| f == "amx_bf16" || f == "avx512_bf16"))
    })
}

#[test]
fn auto_precision_runs_bf16_only_where_the_cpu_has_the_instructions() {
    let bench = |hide: bool, precision: &str| {
        let mut cmd = ciql_tests::command("ciqld");
        cmd.args([
            "bench",
            "update",
            "--batch",
            "8",
            "--hidden",
            "16",
            "--threads",
            "1",
            "--updates",
            "3",
            "--precision",
            precision,
            "--json",
        ]);
        if hide {
            cmd.env("CIQL_CPU_BF16", "off");
        }
        let out = cmd.output().expect("ciqld runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let report: serde_json::Value =
            serde_json::from_slice(&out.stdout).expect("one JSON object");
        assert!(report["updates_per_sec"].as_f64().is_some_and(|r| r > 0.0), "{report}");
        report["precision"].as_str().expect("precision").to_owned()
    };
    // A CPU without the instructions (simulated): auto runs fp32; an explicit bf16 still runs.
    assert_eq!(bench(true, "auto"), "fp32");
    assert_eq!(bench(true, "bf16"), "bf16");
    assert_eq!(bench(false, "auto"), if cpu_has_bf16() { "bf16" } else { "fp32" });
    assert_eq!(bench(false, "fp32"), "fp32");
    let bad = run("ciqld", &["bench", "update", "--precision", "fp16", "--updates", "1"]);
    assert!(
        !bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("precision"),
        "{bad:?}"
    );
}
