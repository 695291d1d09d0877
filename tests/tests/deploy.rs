//! The Dockerfile and compose file name only things that exist: stages, make targets, files
//! and folders the build copies, binaries and subcommands, the port and the data folder.
//! No Docker engine runs here, so this is what keeps them from rotting.
use std::collections::HashMap;

use ciql_tests::{checkout, run, stdout};
use yaml_rust2::{Yaml, YamlLoader};

fn read(name: &str) -> String {
    std::fs::read_to_string(checkout().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Dockerfile instructions (continuation lines joined, comments dropped).
fn instructions() -> Vec<(String, String)> {
    let text = read("Dockerfile").replace("\\\n", " ");
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (op, rest) = l.split_once(char::is_whitespace).unwrap_or((l, ""));
            (op.to_uppercase(), rest.trim().to_owned())
        })
        .collect()
}

fn env_of(instructions: &[(String, String)]) -> HashMap<String, String> {
    instructions
        .iter()
        .filter(|(op, _)| op == "ENV")
        .flat_map(|(_, rest)| {
            rest.split_whitespace()
                .filter_map(|kv| kv.split_once('='))
                .map(|(k, v)| (k.to_owned(), v.to_owned()))
                .collect::<Vec<_>>()
        })
        .collect()
}

fn make_targets() -> Vec<String> {
    read("Makefile")
        .lines()
        .filter_map(|l| {
            l.split_once(':')
                .filter(|(t, _)| {
                    !t.contains(' ')
                        && !t.starts_with('.')
                        && !t.starts_with('\t')
                        && !t.contains('=')
                })
                .map(|(t, _)| t.to_owned())
        })
        .collect()
}

#[test]
fn the_dockerfile_names_only_existing_stages_targets_files_and_ports() {
    let ins = instructions();
    let stages: Vec<String> = ins
        .iter()
        .filter(|(op, _)| op == "FROM")
        .filter_map(|(_, r)| {
            r.split_whitespace().skip_while(|w| !w.eq_ignore_ascii_case("as")).nth(1)
        })
        .map(str::to_owned)
        .collect();
    assert_eq!(stages, ["build", "runtime"]);
    for (_, rest) in ins.iter().filter(|(op, _)| op == "COPY") {
        if let Some(from) = rest.split_whitespace().find_map(|w| w.strip_prefix("--from=")) {
            assert!(
                stages.iter().any(|s| s == from),
                "COPY --from={from}: no such stage in {stages:?}"
            );
        }
    }
    // Every `make X` it runs is a Makefile target; every checkout path it copies exists.
    let targets = make_targets();
    let runs: Vec<&String> = ins.iter().filter(|(op, _)| op == "RUN").map(|(_, r)| r).collect();
    let mut made = Vec::new();
    for r in &runs {
        let words: Vec<&str> = r.split_whitespace().collect();
        // `make X` where a command starts (not the apt package `make`).
        for (i, w) in words.iter().enumerate() {
            // After an operator, or after the variables set for the command.
            let starts = words[..i]
                .iter()
                .rev()
                .find(|w| !w.contains('=') || w.starts_with('-'))
                .is_none_or(|w| matches!(*w, "&&" | ";" | "||"));
            if *w == "make" && starts {
                let target = words.get(i + 1).copied().unwrap_or_default();
                assert!(
                    targets.iter().any(|t| t == target),
                    "make {target}: not a target of the Makefile ({targets:?})"
                );
                made.push(target.to_owned());
            }
        }
        for path in words.iter().filter(|w| w.starts_with("target/") || w.starts_with(".deps/")) {
            let path = path.trim_end_matches("/.");
            let exists = if let Some(bin) = path.strip_prefix("target/release/") {
                // Built by `make build`: a [[bin]] of the workspace.
                read("server/Cargo.toml").contains(&format!("name = \"{bin}\""))
                    || read("client/Cargo.toml").contains(&format!("name = \"{bin}\""))
            } else {
                checkout().join(path).exists()
            };
            assert!(exists, "the Dockerfile copies {path}, which this checkout does not make");
        }
    }
    assert!(made.contains(&"build".to_owned()), "the build stage runs make build");
    assert!(
        read("Makefile").lines().any(|l| l.starts_with("build:") && l.contains("deps")),
        "make build makes its deps first"
    );
    // Limited to what a build needs: `make deps` in full also makes the Python SDK's test
    // environment, which wants python3-venv, a package the build stage does not install (the
    // image failed to build that way). Both scripts of `make deps` honour it.
    assert!(
        runs.iter().any(|r| r.contains("CIQL_DEPS=build make build")),
        "the build stage runs CIQL_DEPS=build make build"
    );
    let skipped = std::process::Command::new(checkout().join("scripts/deps_python.sh"))
        .env("CIQL_DEPS", "build")
        .env("PYTHON", "/nonexistent/python3")
        .output()
        .unwrap();
    assert!(skipped.status.success(), "{}", String::from_utf8_lossy(&skipped.stderr));
    assert!(String::from_utf8_lossy(&skipped.stdout).contains("is not made"));
    assert!(read("scripts/deps.sh").contains(r#"[ "${CIQL_DEPS:-all}" = build ]"#));

    // The runtime's port, data folder, entrypoint and health check agree.
    let env = env_of(&ins);
    let port = env["CIQL_LISTEN"].rsplit(':').next().unwrap().to_owned();
    let get = |op: &str| {
        ins.iter()
            .find(|(o, _)| o == op)
            .map(|(_, r)| r.clone())
            .unwrap_or_else(|| panic!("no {op}"))
    };
    assert_eq!(get("EXPOSE"), port);
    assert!(
        get("HEALTHCHECK").contains(&format!("http://127.0.0.1:{port}"))
            && get("HEALTHCHECK").contains("/opt/ciql/bin/ciql"),
        "{}",
        get("HEALTHCHECK")
    );
    assert!(get("HEALTHCHECK").contains("\"health\""));
    assert!(get("VOLUME").contains(&env["CIQL_DATA_DIR"]));
    assert!(get("ENTRYPOINT").contains("/opt/ciql/bin/ciqld"));
    assert!(runs.iter().any(|r| r.contains("/opt/ciql/bin/")
        && r.contains("target/release/ciqld")
        && r.contains("target/release/ciql")));
    assert!(get("USER") != "root" && runs.iter().any(|r| r.contains("useradd")), "a non-root user");
    // ciqld reads these variables; `serve` is its subcommand.
    let serve = stdout(&run("ciqld", &["serve", "--help"]));
    for var in ["CIQL_DATA_DIR", "CIQL_LISTEN"] {
        assert!(serve.contains(var), "ciqld serve does not read {var}");
    }
    assert!(get("CMD").contains("serve"));
    assert!(
        checkout()
            .join(env["CIQL_ASSETS"].replace("/opt/ciql/assets", ".deps/robosuite/assets"))
            .exists()
    );
    // The build context keeps what the build needs.
    let ignored = read(".dockerignore");
    for needed in ["Makefile", "scripts", "Cargo.lock", "proto", "server", "client", "migrations"] {
        assert!(
            !ignored.lines().any(|l| l.trim().trim_end_matches('/') == needed),
            ".dockerignore drops {needed}"
        );
    }
}

#[test]
fn the_compose_file_builds_an_existing_stage_and_configures_the_token_port_and_volume() {
    let docs = YamlLoader::load_from_str(&read("compose.yaml")).expect("compose.yaml is YAML");
    let compose = &docs[0];
    let service = &compose["services"]["ciqld"];
    assert!(!service.is_badvalue(), "a ciqld service");
    let ins = instructions();
    let env = env_of(&ins);
    let target = service["build"]["target"].as_str().unwrap();
    assert!(
        ins.iter().any(|(op, r)| op == "FROM" && r.ends_with(&format!("AS {target}"))),
        "build.target {target} is no stage"
    );
    assert_eq!(service["build"]["context"].as_str(), Some("."));
    let port = env["CIQL_LISTEN"].rsplit(':').next().unwrap();
    let ports: Vec<&str> =
        service["ports"].as_vec().unwrap().iter().filter_map(Yaml::as_str).collect();
    assert!(
        ports.iter().all(|p| p.rsplit(':').next() == Some(port)),
        "{ports:?} map container port {port}"
    );
    let vars = service["environment"].as_hash().unwrap();
    let serve = stdout(&run("ciqld", &["serve", "--help"]));
    for (k, _) in vars {
        let k = k.as_str().unwrap();
        assert!(serve.contains(k) || k == "CIQL_LOG", "ciqld does not read {k}");
    }
    assert!(vars.contains_key(&Yaml::String("CIQL_TOKEN".into())), "the token is configured");
    let volume = service["volumes"][0].as_str().unwrap();
    let (name, mount) = volume.split_once(':').unwrap();
    assert_eq!(mount, env["CIQL_DATA_DIR"]);
    assert!(!compose["volumes"][name].is_badvalue(), "volume {name} is declared");
    let command: Vec<&str> =
        service["command"].as_vec().unwrap().iter().filter_map(Yaml::as_str).collect();
    assert_eq!(command, ["serve"]);
}

#[test]
fn the_cluster_profile_runs_postgres_an_api_that_trains_nothing_and_two_workers_on_shared_artifacts()
 {
    let docs = YamlLoader::load_from_str(&read("compose.yaml")).expect("compose.yaml is YAML");
    let compose = &docs[0];
    let services = &compose["services"];
    let profile = |name: &str| -> Vec<String> {
        services[name]["profiles"]
            .as_vec()
            .map(|v| v.iter().filter_map(Yaml::as_str).map(str::to_owned).collect())
            .unwrap_or_default()
    };
    for name in ["postgres", "api", "worker-1", "worker-2"] {
        assert_eq!(profile(name), ["cluster"], "{name} is in the cluster profile");
    }
    assert!(profile("ciqld").is_empty(), "the single-node ciqld stays the default");
    let dockerfile = read("Dockerfile");
    let mut names = Vec::new();
    for name in ["api", "worker-1", "worker-2"] {
        let s = &services[name];
        let command: Vec<&str> =
            s["command"].as_vec().unwrap().iter().filter_map(Yaml::as_str).collect();
        let help = stdout(&run("ciqld", &[command[0], "--help"]));
        for flag in command.iter().filter(|a| a.starts_with("--")) {
            assert!(help.contains(flag), "ciqld {} has no {flag}", command[0]);
        }
        let name_at = command.iter().position(|a| *a == "--name").expect("a --name");
        names.push(command[name_at + 1].to_owned());
        let env = s["environment"].as_hash().unwrap();
        for (k, _) in env {
            let k = k.as_str().unwrap();
            assert!(help.contains(k) || k == "CIQL_LOG", "ciqld {} does not read {k}", command[0]);
        }
        let database = env[&Yaml::String("CIQL_DATABASE".into())].as_str().unwrap();
        assert!(
            database.starts_with("postgres://") && database.contains("@postgres:5432/"),
            "{database}"
        );
        let artifacts = env[&Yaml::String("CIQL_ARTIFACTS".into())].as_str().unwrap();
        let volume = s["volumes"][0].as_str().unwrap();
        let (volume, mount) = volume.split_once(':').unwrap();
        assert_eq!((volume, mount), ("ciql-artifacts", artifacts), "{name} shares the artifacts");
        assert!(!compose["volumes"][volume].is_badvalue(), "volume {volume} is declared");
        // The image makes the folder for its user, so the named volume starts writable.
        assert!(
            dockerfile.contains(artifacts)
                && dockerfile.contains(&format!("chown ciql /var/lib/ciql {artifacts}")),
            "the Dockerfile makes {artifacts} for ciql"
        );
        assert_eq!(s["depends_on"]["postgres"]["condition"].as_str(), Some("service_healthy"));
    }
    assert_eq!(services["api"]["command"][2].as_str(), Some("0"), "the API process trains nothing");
    // A worker serves no gRPC, so the image's health check (gRPC health) cannot speak for it:
    // its own is the health file its heartbeat writes, read by `ciqld health`.
    let health_help = stdout(&run("ciqld", &["health", "--help"]));
    for name in ["worker-1", "worker-2"] {
        let s = &services[name];
        let test: Vec<&str> =
            s["healthcheck"]["test"].as_vec().unwrap().iter().filter_map(Yaml::as_str).collect();
        assert_eq!(test, ["CMD", "/opt/ciql/bin/ciqld", "health"], "{name}");
        let file = s["environment"]["CIQL_HEALTH_FILE"].as_str().expect("CIQL_HEALTH_FILE");
        assert!(file.starts_with("/tmp/"), "{name} writes its health where its user may");
        assert!(health_help.contains("CIQL_HEALTH_FILE"));
    }
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 3, "every process has its own worker name");
    assert!(!compose["volumes"]["ciql-pg"].is_badvalue());
}

#[test]
fn the_compose_dashboard_runs_ciql_ui_with_flags_and_variables_it_reads() {
    let docs = YamlLoader::load_from_str(&read("compose.yaml")).expect("compose.yaml is YAML");
    let ui = &docs[0]["services"]["ui"];
    let entrypoint: Vec<&str> =
        ui["entrypoint"].as_vec().unwrap().iter().filter_map(Yaml::as_str).collect();
    assert_eq!(entrypoint, ["/opt/ciql/bin/ciql"], "the thin client serves the dashboard");
    assert!(read("Dockerfile").contains("target/release/ciql /opt/ciql/bin/"));
    let command: Vec<&str> =
        ui["command"].as_vec().unwrap().iter().filter_map(Yaml::as_str).collect();
    assert_eq!(command[0], "ui");
    let help = stdout(&run("ciql", &["ui", "--help"]));
    for flag in command.iter().filter(|a| a.starts_with("--")) {
        assert!(help.contains(flag), "ciql ui has no {flag}");
    }
    for (k, _) in ui["environment"].as_hash().unwrap() {
        let k = k.as_str().unwrap();
        assert!(help.contains(k), "ciql ui does not read {k}");
    }
    let port = ui["ports"][0].as_str().unwrap();
    assert!(port.starts_with("127.0.0.1:"), "the dashboard is published on loopback only: {port}");
    assert!(command.join(" ").contains(&format!("0.0.0.0:{}", port.rsplit(':').next().unwrap())));
}

/// The metric names the README's table lists (rows starting "| `ciql_...` |").
fn documented_metrics() -> Vec<String> {
    read("README.md")
        .lines()
        .filter_map(|l| l.strip_prefix("| `ciql_"))
        .filter_map(|l| l.split_once('`'))
        .map(|(name, _)| format!("ciql_{name}"))
        .collect()
}

/// The metric names a PromQL expression reads (identifiers starting `ciql_`), with the
/// suffixes a histogram's series carry taken off.
fn metrics_in(expr: &str) -> Vec<String> {
    let mut names = Vec::new();
    let mut rest = expr;
    while let Some(at) = rest.find("ciql_") {
        let tail = &rest[at..];
        let end =
            tail.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).unwrap_or(tail.len());
        let name = &tail[..end];
        let base =
            ["_bucket", "_sum", "_count"].iter().find_map(|s| name.strip_suffix(s)).unwrap_or(name);
        names.push(base.to_owned());
        rest = &tail[end..];
    }
    names
}

#[test]
fn the_observability_profile_scrapes_every_ciqld_and_its_board_reads_only_documented_metrics() {
    let docs = YamlLoader::load_from_str(&read("compose.yaml")).expect("compose.yaml is YAML");
    let services = &docs[0]["services"];
    // Every service that runs ciqld serves metrics, and Prometheus scrapes each at that port.
    let config = read("deploy/prometheus/prometheus.yml");
    let prometheus = &YamlLoader::load_from_str(&config).unwrap()[0];
    let targets: Vec<String> = prometheus["scrape_configs"][0]["static_configs"]
        .as_vec()
        .unwrap()
        .iter()
        .flat_map(|c| c["targets"].as_vec().unwrap().iter().map(|t| t.as_str().unwrap().to_owned()))
        .collect();
    let mut ciqld = Vec::new();
    for (name, service) in services.as_hash().unwrap() {
        let name = name.as_str().unwrap();
        let runs_ciqld =
            service["image"].as_str() == Some("ciql:0.1.0") && service["entrypoint"].is_badvalue();
        if !runs_ciqld {
            continue;
        }
        let addr = service["environment"]["CIQL_METRICS_ADDR"]
            .as_str()
            .unwrap_or_else(|| panic!("{name} runs ciqld without CIQL_METRICS_ADDR"));
        let port = addr.rsplit(':').next().unwrap();
        assert!(
            targets.contains(&format!("{name}:{port}")),
            "Prometheus does not scrape {name}:{port}"
        );
        ciqld.push(name.to_owned());
    }
    assert_eq!(targets.len(), ciqld.len(), "{targets:?} against {ciqld:?}");
    let help = stdout(&run("ciqld", &["serve", "--help"]));
    assert!(help.contains("--metrics-addr") && help.contains("CIQL_METRICS_ADDR"));
    let help = stdout(&run("ciqld", &["worker", "--help"]));
    assert!(help.contains("--metrics-addr") && help.contains("CIQL_METRICS_ADDR"));

    // Prometheus and Grafana mount files of the repository, published on loopback only.
    for name in ["prometheus", "grafana"] {
        let service = &services[name];
        let profiles: Vec<&str> =
            service["profiles"].as_vec().unwrap().iter().filter_map(Yaml::as_str).collect();
        assert_eq!(profiles, ["observability"], "{name}");
        assert!(service["ports"][0].as_str().unwrap().starts_with("127.0.0.1:"), "{name}");
        for volume in service["volumes"].as_vec().unwrap() {
            let from = volume.as_str().unwrap().split(':').next().unwrap();
            if let Some(path) = from.strip_prefix("./") {
                assert!(checkout().join(path).exists(), "{name} mounts missing {path}");
            } else {
                assert!(!docs[0]["volumes"][from].is_badvalue(), "volume {from} is declared");
            }
        }
    }
    // The board reads the provisioned data source, and only metrics ciqld exports.
    let datasource = read("deploy/grafana/provisioning/datasources/prometheus.yml");
    let uid = YamlLoader::load_from_str(&datasource).unwrap()[0]["datasources"][0]["uid"]
        .as_str()
        .unwrap()
        .to_owned();
    let board: serde_json::Value =
        serde_json::from_str(&read("deploy/grafana/dashboards/ciql.json"))
            .expect("the board is JSON");
    let documented = documented_metrics();
    assert!(documented.len() > 30, "{documented:?}");
    let panels = board["panels"].as_array().unwrap();
    assert!(panels.len() >= 4);
    for panel in panels {
        assert_eq!(panel["datasource"]["uid"], uid.as_str(), "{}", panel["title"]);
        for target in panel["targets"].as_array().unwrap() {
            let expr = target["expr"].as_str().unwrap();
            let used = metrics_in(expr);
            assert!(!used.is_empty(), "{expr}");
            for m in used {
                assert!(
                    documented.contains(&m),
                    "{} reads {m}, which the README does not list",
                    panel["title"]
                );
            }
        }
    }
    let titles: Vec<&str> = panels.iter().filter_map(|p| p["title"].as_str()).collect();
    for wanted in ["Act latency", "Jobs by state", "Updates per second, by job", "Worker leases"] {
        assert!(titles.contains(&wanted), "the board has no panel {wanted:?}: {titles:?}");
    }
}

/// compose interpolates every service when it reads the file, also those of profiles not
/// started: a `${VAR:?}` (required) in the cluster's PostgreSQL or the observability
/// profile's Grafana stopped `docker compose up` of the single server, and of the cluster,
/// unless every profile's secrets were set. A required variable is one every profile needs:
/// one the default services require too.
#[test]
fn only_variables_every_profile_needs_are_required_when_compose_reads_the_file() {
    let docs = YamlLoader::load_from_str(&read("compose.yaml")).expect("compose.yaml is YAML");
    let services = docs[0]["services"].as_hash().expect("services");
    let required = |service: &Yaml| -> Vec<String> {
        let text = format!("{service:?}");
        text.match_indices("${")
            .filter_map(|(at, _)| {
                let rest = &text[at + 2..];
                let name: String =
                    rest.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
                rest[name.len()..].starts_with(":?").then_some(name)
            })
            .collect()
    };
    let (mut default, mut profiled) = (Vec::new(), Vec::new());
    for (name, service) in services {
        let name = name.as_str().unwrap().to_owned();
        for var in required(service) {
            if service["profiles"].is_badvalue() {
                default.push(var);
            } else {
                profiled.push((name.clone(), var));
            }
        }
    }
    assert!(default.contains(&"CIQL_TOKEN".to_owned()), "the server requires CIQL_TOKEN");
    for (service, var) in &profiled {
        assert!(
            default.contains(var),
            "{service} requires ${{{var}:?}}, which `docker compose up` of the default services \
             would then need too"
        );
    }
    // The profiles' secrets are checked where they are used: PostgreSQL refuses an empty
    // password, and Grafana's entrypoint stops with the variable's name.
    let grafana = format!("{:?}", services[&Yaml::String("grafana".into())]["entrypoint"]);
    assert!(grafana.contains("CIQL_GRAFANA_PASSWORD") && grafana.contains("exit 1"), "{grafana}");
}

/// `make deps` on a disk that cannot take the downloads stops before it starts them and says
/// how much it needs and has (CI once ran out of space half-way through pip's install of the
/// SDK's test environment, with only pip's `[Errno 28]` to show for it); a disk that can, passes.
#[test]
fn make_deps_says_when_the_disk_cannot_take_the_downloads() {
    let check = |need_mib: u64| {
        std::process::Command::new("bash")
            .arg("-c")
            .arg(format!(
                ". scripts/disk.sh && need_free_mib {} {need_mib} 'the test download'",
                std::env::temp_dir().display()
            ))
            .current_dir(checkout())
            .output()
            .unwrap()
    };
    let refused = check(u64::MAX / 2);
    assert!(!refused.status.success());
    let message = String::from_utf8_lossy(&refused.stderr);
    assert!(message.contains("the test download needs about"), "{message}");
    assert!(message.contains("MiB free on the disk holding"), "{message}");
    let passed = check(1);
    assert!(passed.status.success(), "{}", String::from_utf8_lossy(&passed.stderr));
    for script in ["scripts/deps.sh", "scripts/deps_python.sh"] {
        let text = read(script);
        assert!(text.contains("need_free_mib"), "{script} checks the free space first");
        assert!(text.contains("--no-cache-dir"), "{script} keeps no second copy in pip's cache");
    }
}
