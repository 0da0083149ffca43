//! `cargo xtask eval | report | record` end to end on the bundled data.

use base64::Engine;

mod common;
use common::{run, s, tmp};

/// `eval` of the frontier agent on one start per test floor plan, `steps`
/// steps each.
fn floorplan_eval(steps: &'static str) -> Vec<&'static str> {
    vec![
        "eval",
        "--method",
        "frontier",
        "--dataset",
        "floorplans",
        "--split",
        "test",
        "--episodes-per-scene",
        "1",
        "--steps",
        steps,
    ]
}

/// `report --html`'s page holds the tables, the figures and the episode
/// data inline (nothing from the network); in headless Chromium (where
/// installed; required with `LEXO_REQUIRE_CHROMIUM`, as `scripts/test` sets it) it
/// renders the table and its replay moves the agent.
fn html_report_renders(page: &std::path::Path, episodes: usize) {
    let html = std::fs::read_to_string(page).expect("index.html");
    assert!(
        html.contains("<td>frontier</td><td>floorplans</td>"),
        "the table"
    );
    assert!(html.matches("<svg").count() >= 3, "the figures inline");
    assert!(!html.contains("<script src"), "no external scripts");
    let chromium = ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .find(|c| {
            std::process::Command::new(c)
                .arg("--version")
                .output()
                .is_ok_and(|o| o.status.success())
        });
    let Some(chromium) = chromium else {
        assert!(
            std::env::var_os("LEXO_REQUIRE_CHROMIUM").is_none(),
            "LEXO_REQUIRE_CHROMIUM is set but no chromium was found"
        );
        eprintln!("no chromium: the HTML report was checked as text only");
        return;
    };
    let profile = tmp("chromium-profile");
    let o = std::process::Command::new(chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--virtual-time-budget=5000",
            "--dump-dom",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("file://{}#selftest", page.display()))
        .output()
        .expect("chromium");
    let dom = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        dom.contains("<td>frontier</td><td>floorplans</td>"),
        "rendered table"
    );
    let needle = "<pre id=\"selftest\">";
    let start = dom.find(needle).expect("the self-test output") + needle.len();
    let end = start
        + dom[start..]
            .find("</pre>")
            .expect("end of the self-test output");
    let v: serde_json::Value = serde_json::from_str(&dom[start..end]).expect("self-test JSON");
    assert_eq!(v["moved"], true, "{v}");
    assert_eq!(v["episodes"].as_u64(), Some(4.min(episodes) as u64), "{v}");
    assert!(
        v["last"].as_str().is_some_and(|t| t.contains("coverage")),
        "{v}"
    );
    let _ = std::fs::remove_dir_all(&profile);
}

/// The bytes of a message's base64 `data` field.
fn b64(v: &serde_json::Value) -> Vec<u8> {
    base64::engine::general_purpose::STANDARD
        .decode(v["data"].as_str().expect("data"))
        .expect("base64")
}

/// The `results.json` an evaluation wrote to `dir`.
fn results_json(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("results.json")).expect("results"))
        .expect("JSON")
}

#[test]
fn eval_and_report_on_the_bundled_floor_plans() {
    let out = tmp("eval-floorplans");
    let mut args = floorplan_eval("150");
    args.extend(["--quiet", "--out", s(&out)]);
    let (ok, _, err) = run(&args);
    assert!(ok, "{err}");
    let bytes = std::fs::read(out.join("results.json")).expect("results.json");
    let r: serde_json::Value = serde_json::from_slice(&bytes).expect("JSON");
    let eps = r["episodes"].as_array().expect("episodes");
    assert!(eps.len() >= 5, "{} episodes", eps.len());
    for e in eps {
        let cov: Vec<f64> = e["coverage"]
            .as_array()
            .expect("coverage")
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect();
        assert_eq!(cov.len(), 150);
        assert!(cov.windows(2).all(|w| w[1] >= w[0]), "coverage never drops");
        // 150 steps explore some of every plan: a share of the small ones,
        // at least a few square metres of the large ones (whose maps grow
        // to cover them, so the share is small).
        let m2 = e["coverage_m2"][149].as_f64().expect("covered m2");
        assert!(
            cov[149] <= 1.0 && (cov[149] > 0.05 || m2 > 10.0),
            "{}: coverage {} ({m2} m2)",
            e["scene"],
            cov[149]
        );
        let taken = e["steps_taken"].as_u64().expect("steps");
        assert!(
            taken == 150 || e["ended"] == "explored",
            "{}: stalled after {taken} steps",
            e["scene"]
        );
        assert!(!e["macros"].as_array().expect("macros").is_empty());
    }
    // Resuming reuses the finished episodes and gives the same file; a
    // fresh run gives it too (deterministic).
    std::fs::remove_file(out.join("results.json")).expect("rm");
    let mut resume = args.to_vec();
    resume.push("--resume");
    assert!(run(&resume).0);
    let resumed = std::fs::read(out.join("results.json")).expect("results");
    assert!(
        resumed == bytes,
        "resumed results differ ({} vs {} bytes)",
        resumed.len(),
        bytes.len()
    );
    let again = tmp("eval-floorplans-again");
    let mut fresh = args.to_vec();
    let last = fresh.len() - 1;
    fresh[last] = s(&again);
    assert!(run(&fresh).0);
    let fresh_bytes = std::fs::read(again.join("results.json")).expect("results");
    assert!(
        fresh_bytes == bytes,
        "same seed, different results ({} vs {} bytes)",
        fresh_bytes.len(),
        bytes.len()
    );

    let (ok, stdout, err) = run(&["report", s(&out), "--html"]);
    assert!(ok, "{err}");
    assert!(stdout.contains("| frontier | floorplans |"), "{stdout}");
    html_report_renders(&out.join("index.html"), eps.len());
    let table = std::fs::read_to_string(out.join("table.md")).expect("table.md");
    assert!(table.contains("Coverage @ 500"));
    // The trajectory-length table: 150 steps hold fewer than 200 forward
    // moves, so every episode counts there with its final coverage.
    let finals: Vec<f64> = eps
        .iter()
        .map(|e| e["coverage"][149].as_f64().expect("coverage"))
        .collect();
    let mean = finals.iter().sum::<f64>() / finals.len() as f64;
    let row = table
        .lines()
        .filter(|l| l.starts_with("| frontier | floorplans |"))
        .find(|l| l.matches('|').count() == 6)
        .expect("a row of the length table");
    let at_200 = row.split('|').nth(4).expect("cell").trim();
    assert!(
        at_200.starts_with(&format!("{mean:.3} ±")),
        "{row} vs {mean}"
    );
    for f in [
        "coverage_vs_steps",
        "coverage_vs_length",
        "trajectories_frontier_floorplans",
    ] {
        let png =
            image::open(out.join(format!("{f}.png"))).unwrap_or_else(|e| panic!("{f}.png: {e}"));
        assert!(png.width() > 100);
        let svg = std::fs::read_to_string(out.join(format!("{f}.svg"))).expect("svg");
        assert!(svg.starts_with("<svg") && svg.contains("</svg>"), "{f}.svg");
    }
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(&again);
}

#[test]
fn record_writes_readable_mcap_even_when_cut_short() {
    let out = tmp("eval-record");
    let file = out.join("ep.mcap");
    let (ok, _, err) = run(&[
        "record",
        "--scene",
        "procgen-small:small-0050",
        "--steps",
        "25",
        "--map-every",
        "5",
        "--out",
        s(&file),
    ]);
    assert!(ok, "{err}");
    let bytes = std::fs::read(&file).expect("mcap");
    let mut topics = std::collections::BTreeMap::<String, usize>::new();
    let mut checked_image = false;
    for m in mcap::MessageStream::new(&bytes).expect("mcap header") {
        let m = m.expect("valid message");
        *topics.entry(m.channel.topic.clone()).or_default() += 1;
        let schema = m.channel.schema.as_ref().expect("schema");
        assert_eq!(schema.encoding, "jsonschema");
        assert_eq!(m.channel.message_encoding, "json");
        let v: serde_json::Value = serde_json::from_slice(&m.data).expect("JSON message");
        if m.channel.topic == "/camera/rgb" && !checked_image {
            // RGB as JPEG, depth as 16-bit PNG in millimetres.
            assert_eq!(schema.name, "foxglove.CompressedImage");
            assert_eq!(v["format"], "jpeg");
            let rgb = image::load_from_memory(&b64(&v)).expect("a JPEG");
            assert_eq!((rgb.width(), rgb.height()), (128, 128));
            checked_image = true;
        }
        if m.channel.topic == "/camera/depth" {
            assert_eq!(v["format"], "png");
            let d = image::load_from_memory(&b64(&v))
                .expect("a PNG")
                .into_luma16();
            assert_eq!(d.dimensions(), (128, 128));
            // Millimetres: indoors, within the sensor's 10 m, mostly hit.
            let hit: Vec<u16> = d.pixels().map(|p| p.0[0]).filter(|&v| v > 0).collect();
            assert!(hit.len() > 128 * 128 / 2, "{} pixels hit", hit.len());
            assert!(hit.iter().all(|&v| v <= 10_000), "beyond the range");
            assert!(hit.iter().any(|&v| v > 500), "no depth beyond 0.5 m");
        }
        if m.channel.topic == "/agent/decision" {
            let kind = v["macro_action"].as_str().expect("macro_action");
            assert!(kind == "navigate" || kind == "look_around", "{v}");
        }
        if m.channel.topic == "/map" {
            assert_eq!(schema.name, "foxglove.Grid");
            assert_eq!(v["fields"].as_array().expect("fields").len(), 5);
        }
    }
    assert!(checked_image);
    assert!(topics["/agent/decision"] >= 1);
    // Every chunk is zstd-compressed.
    let mut chunks = 0;
    for r in mcap::read::LinearReader::new(&bytes).expect("records") {
        if let mcap::records::Record::Chunk { header, .. } = r.expect("record") {
            assert_eq!(header.compression, "zstd");
            chunks += 1;
        }
    }
    assert!(chunks >= 25, "{chunks} chunks");
    assert_eq!(topics["/camera/rgb"], 25);
    assert_eq!(topics["/camera/depth"], 25);
    assert_eq!(topics["/agent/pose"], 25);
    assert!(topics["/map"] >= 5);
    // Cut the file as a killed run would leave it: every complete step
    // before the cut still reads.
    let cut = &bytes[..bytes.len() * 3 / 5];
    let mut n = 0;
    for m in mcap::MessageStream::new_with_options(cut, mcap::read::Options::IgnoreEndMagic.into())
        .expect("header")
    {
        match m {
            Ok(_) => n += 1,
            Err(_) => break,
        }
    }
    assert!(
        n >= 40,
        "only {n} messages readable from the truncated file"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_trained_policy_records_the_episode_its_evaluation_runs() {
    let ckpt = testkit::workspace_path("crates/py/tests/data/tiny-full.safetensors");
    let ev = tmp("record-policy-eval");
    let (ok, _, err) = run(&[
        "eval",
        "--checkpoint",
        s(&ckpt),
        "--dataset",
        "floorplans",
        "--split",
        "test",
        "--episodes-per-scene",
        "1",
        "--steps",
        "40",
        "--quiet",
        "--out",
        s(&ev),
    ]);
    assert!(ok, "{err}");
    let r = results_json(&ev);
    let e = &r["episodes"][0];
    let scene = format!("floorplans:{}", e["scene"].as_str().expect("scene"));
    let file = ev.join("ep.mcap");
    let (ok, _, err) = run(&[
        "record",
        "--checkpoint",
        s(&ckpt),
        "--scene",
        &scene,
        "--steps",
        "40",
        "--out",
        s(&file),
    ]);
    assert!(ok, "{err}");
    let bytes = std::fs::read(&file).expect("mcap");
    let (mut poses, mut decisions) = (Vec::new(), 0);
    for m in mcap::MessageStream::new(&bytes).expect("mcap header") {
        let m = m.expect("valid message");
        let v: serde_json::Value = serde_json::from_slice(&m.data).expect("JSON");
        match m.channel.topic.as_str() {
            "/agent/pose" => {
                let p = &v["pose"]["position"];
                poses.push([p["x"].as_f64().expect("x"), p["z"].as_f64().expect("z")]);
            }
            "/agent/decision" => {
                // A learned decision carries its option and the values it
                // was chosen on.
                assert!(v["option"].as_u64().is_some_and(|o| o < 2), "{v}");
                assert_eq!(v["values"].as_array().map(Vec::len), Some(2), "{v}");
                decisions += 1;
            }
            _ => {}
        }
    }
    assert!(decisions >= 1);
    // Step for step the trajectory of the evaluation's episode: the same
    // start, the same policy seed.
    let want: Vec<[f64; 2]> = e["trajectory"]
        .as_array()
        .expect("trajectory")
        .iter()
        .map(|p| [p[0].as_f64().expect("x"), p[1].as_f64().expect("z")])
        .collect();
    assert_eq!(
        poses.len(),
        e["steps_taken"].as_u64().expect("steps") as usize
    );
    for (k, (a, b)) in poses
        .iter()
        .zip(want.iter().skip(want.len() - poses.len()))
        .enumerate()
    {
        assert!(
            (a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4,
            "step {k}: {a:?} vs {b:?}"
        );
    }
    let (ok, _, err) = run(&[
        "record",
        "--method",
        "magic",
        "--scene",
        &scene,
        "--out",
        s(&file),
    ]);
    assert!(!ok && err.contains("--checkpoint"), "{err}");
    let _ = std::fs::remove_dir_all(&ev);
}

/// Buildings wider than the default map get a map that covers them:
/// coverage counts the whole building (more floor than a 25.6 m window
/// holds), and the frontier agent explores past the first window.
#[test]
fn an_evaluation_in_wide_buildings_reaches_past_the_first_window() {
    let out = tmp("eval-wide");
    let (ok, _, err) = run(&[
        "eval",
        "--method",
        "frontier",
        "--dataset",
        "procgen-wide",
        "--split",
        "test",
        "--episodes-per-scene",
        "1",
        "--steps",
        "1000",
        "--quiet",
        "--out",
        s(&out),
    ]);
    assert!(ok, "{err}");
    let r = results_json(&out);
    let window_m2 = 25.6 * 25.6;
    let mut beyond = 0;
    for e in r["episodes"].as_array().expect("episodes") {
        let area = e["explorable_m2"].as_f64().expect("area");
        assert!(area > window_m2, "{}: {area} m2 explorable", e["scene"]);
        let m = &e["final_map"];
        let (rows, cols) = (
            m["rows"].as_u64().expect("rows") as usize,
            m["cols"].as_u64().expect("cols") as usize,
        );
        assert!(rows > 512 && rows == cols, "{rows} x {cols}");
        // Explored cells (free, frontier, visited) outside the central
        // 512 x 512 window.
        let (lo, hi) = ((rows - 512) / 2, (rows - 512) / 2 + 512);
        let mut i = 0usize;
        let mut outside = 0usize;
        for run in m["rle"].as_array().expect("rle") {
            let (k, n) = (
                run[0].as_u64().expect("k"),
                run[1].as_u64().expect("n") as usize,
            );
            if matches!(k, 1 | 3 | 4) {
                for j in i..i + n {
                    let (r, c) = (j / cols, j % cols);
                    if !(lo..hi).contains(&r) || !(lo..hi).contains(&c) {
                        outside += 1;
                    }
                }
            }
            i += n;
        }
        beyond += usize::from(outside > 0);
    }
    assert!(beyond >= 1, "no episode explored past the first window");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn bad_arguments_fail_cleanly() {
    for (args, needle) in [
        (
            vec![
                "eval",
                "--method",
                "magic",
                "--dataset",
                "floorplans",
                "--out",
                "/tmp/x",
            ],
            "magic",
        ),
        (vec!["eval", "--dataset", "nope", "--out", "/tmp/x"], "nope"),
        (
            vec![
                "eval",
                "--stall-snap",
                "2",
                "--dataset",
                "floorplans",
                "--out",
                "/tmp/x",
            ],
            "--stall-snap applies to learned",
        ),
        (
            vec![
                "eval",
                "--dataset",
                "floorplans",
                "--steps",
                "0",
                "--out",
                "/tmp/x",
            ],
            "--steps",
        ),
        (vec!["report", "/nonexistent/dir"], "results.json"),
        (
            vec![
                "record",
                "--scene",
                "procgen-small:no-such",
                "--out",
                "/tmp/x.mcap",
            ],
            "no-such",
        ),
        (
            vec![
                "record",
                "--scene",
                "procgen-smal:small-0048",
                "--out",
                "/tmp/x.mcap",
            ],
            "unknown dataset \"procgen-smal\" (known: procgen-small",
        ),
    ] {
        let (ok, _, err) = run(&args);
        assert!(!ok, "{args:?} should fail");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: expected {needle:?} in {err}"
        );
    }
}

/// `eval` of `method` on one start per test floor plan, `steps` steps
/// each, quietly into `out`, with `extra` arguments.
fn one_start_each(
    method: &str,
    steps: &str,
    out: &std::path::Path,
    extra: &[&str],
) -> (bool, String, String) {
    let mut args = vec![
        "eval",
        "--method",
        method,
        "--dataset",
        "floorplans",
        "--episodes-per-scene",
        "1",
        "--steps",
        steps,
        "--quiet",
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// An `--env-config` file of `text` is refused cleanly, naming `key` and
/// the file.
fn bad_env_config_is_named(d: &std::path::Path, text: &str, key: &str) {
    let bad = d.join("bad.toml");
    std::fs::write(&bad, text).expect("toml");
    let (ok, _, err) = one_start_each("frontier", "20", &d.join("bad"), &["--env-config", s(&bad)]);
    assert!(!ok, "{text} accepted");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains(key) && err.contains("bad.toml"),
        "{text}: {err}"
    );
}

/// Coverage after each episode's first step, and the recorded field of view.
fn first_step_coverage(dir: &std::path::Path) -> (Vec<f64>, f64) {
    let bytes = std::fs::read(dir.join("results.json")).expect("results.json");
    let r: serde_json::Value = serde_json::from_slice(&bytes).expect("JSON");
    let first = r["episodes"]
        .as_array()
        .expect("episodes")
        .iter()
        .map(|e| e["coverage"][0].as_f64().expect("coverage"))
        .collect();
    (first, r["env"]["sensor"]["hfov_deg"].as_f64().expect("env"))
}

#[test]
fn env_config_sets_the_camera_and_names_bad_keys() {
    let d = tmp("eval-env");
    let narrow = d.join("narrow.toml");
    // A training config's other tables are ignored.
    std::fs::write(&narrow, "episodes = 3\n[env.sensor]\nhfov_deg = 45.0\n").expect("toml");
    let eval = |out: &std::path::Path, extra: &[&str]| one_start_each("frontier", "20", out, extra);
    let (ok, _, err) = eval(&d.join("wide"), &[]);
    assert!(ok, "{err}");
    let (ok, _, err) = eval(
        &d.join("narrow"),
        &["--env-config", s(&narrow), "--label", "frontier-45"],
    );
    assert!(ok, "{err}");
    let (wide, wide_fov) = first_step_coverage(&d.join("wide"));
    let (thin, thin_fov) = first_step_coverage(&d.join("narrow"));
    assert_eq!((wide_fov, thin_fov), (90.0, 45.0));
    // From the same start poses, one step of a 45 degree camera maps no
    // more than one of a 90 degree camera, and less over all episodes.
    assert_eq!(wide.len(), thin.len());
    for (w, t) in wide.iter().zip(&thin) {
        assert!(t <= w, "45 degrees saw more ({t}) than 90 ({w})");
    }
    assert!(thin.iter().sum::<f64>() < 0.8 * wide.iter().sum::<f64>());
    // The report says the environments differ, and will not pool two
    // environments under one name.
    let report = |dirs: [&str; 2]| {
        run(&[
            "report",
            dirs[0],
            dirs[1],
            "--trajectories",
            "0",
            "--out",
            s(&d.join("r")),
        ])
    };
    let (ok, stdout, err) = report([s(&d.join("wide")), s(&d.join("narrow"))]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("different environments") && stdout.contains("45 degree field of view"),
        "{stdout}"
    );
    assert!(d.join("r/coverage_vs_steps.png").exists());
    assert!(
        !d.join("r/trajectories_frontier_floorplans.png").exists(),
        "--trajectories 0 draws none"
    );
    let (ok, _, err) = eval(&d.join("unlabelled"), &["--env-config", s(&narrow)]);
    assert!(ok, "{err}");
    let (ok, _, err) = report([s(&d.join("wide")), s(&d.join("unlabelled"))]);
    assert!(!ok && err.contains("--label"), "{err}");

    for (text, key) in [
        ("[env.sensor]\nhfov = 45.0\n", "hfov"),
        ("[env.sensor]\nhfov_deg = 0.0\n", "env.sensor.hfov_deg"),
        ("[env.map]\nmax_range_m = -1.0\n", "env.map.max_range_m"),
        ("[env.actions]\nturn_rad = 0.0\n", "env.actions.turn_rad"),
    ] {
        bad_env_config_is_named(&d, text, key);
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// How each episode's navigations ended: (all, those ended by "frontier
/// seen").
fn navigation_endings(dir: &std::path::Path) -> (usize, usize) {
    let r = results_json(dir);
    let navs: Vec<&serde_json::Value> = r["episodes"]
        .as_array()
        .expect("episodes")
        .iter()
        .flat_map(|e| e["macros"].as_array().expect("macros"))
        .filter(|m| m["action"].get("Navigate").is_some())
        .collect();
    let seen = navs.iter().filter(|m| m["status"] == "Explored").count();
    (navs.len(), seen)
}

/// The `[macros]` table of `--env-config` sets a scripted agent's
/// macro-actions: without "frontier seen" no navigation ends on it, the
/// results say what ran, a report will not pool it with the defaults
/// under one name, and bad keys are named with the file.
#[test]
fn env_config_sets_a_scripted_agents_macro_actions() {
    let d = tmp("eval-macros");
    let commit = d.join("commit.toml");
    std::fs::write(&commit, "[macros]\nstop_when_explored = false\n").expect("toml");
    let eval = |out: &std::path::Path, extra: &[&str]| {
        one_start_each("frontier-nosweep", "150", out, extra)
    };
    let (ok, _, err) = eval(&d.join("default"), &[]);
    assert!(ok, "{err}");
    let (ok, _, err) = eval(&d.join("commit"), &["--env-config", s(&commit)]);
    assert!(ok, "{err}");
    let (all, seen) = navigation_endings(&d.join("default"));
    assert!(all > 0 && seen > 0, "the defaults end on frontier seen");
    let (all, seen) = navigation_endings(&d.join("commit"));
    assert!(
        all > 0 && seen == 0,
        "{seen} of {all} ended on frontier seen"
    );
    assert!(results_json(&d.join("default")).get("macros").is_none());
    let m = &results_json(&d.join("commit"))["macros"];
    assert_eq!(m["stop_when_explored"], false, "{m}");
    assert_eq!(m["max_steps"], 50, "{m}");

    let (ok, _, err) = run(&[
        "report",
        s(&d.join("default")),
        s(&d.join("commit")),
        "--trajectories",
        "0",
        "--out",
        s(&d.join("r")),
    ]);
    assert!(
        !ok && err.contains("macro-actions") && err.contains("--label"),
        "{err}"
    );

    for (text, key) in [
        ("[macros]\nmax_steps = 0\n", "macros.max_steps"),
        ("[macros]\nstop_when_seen = false\n", "stop_when_seen"),
    ] {
        bad_env_config_is_named(&d, text, key);
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// `eval --shard I/N` run as a Slurm array would run it (the array script
/// in a loop over the task ids, no scheduler), then `merge`: the same
/// results as the unsharded run, episode for episode; and `merge` refuses
/// what does not add up, naming the shard.
#[test]
fn three_shards_through_the_array_script_merge_to_the_unsharded_run() {
    let out = tmp("eval-shards");
    let eval = floorplan_eval("60");
    let common = &eval[1..];
    let whole = out.join("whole");
    let mut args = vec!["eval", "--quiet", "--out", s(&whole)];
    args.extend(common);
    let (ok, _, err) = run(&args);
    assert!(ok, "{err}");
    let script = xtask::workspace_root().join("scripts/slurm_eval.sh");
    for id in 0..3 {
        let o = std::process::Command::new("bash")
            .arg(&script)
            .args(common)
            .env("SLURM_ARRAY_TASK_ID", id.to_string())
            .env("SLURM_ARRAY_TASK_COUNT", "3")
            .env("OUT", &out)
            .env("XTASK", env!("CARGO_BIN_EXE_xtask"))
            .output()
            .expect("bash");
        assert!(
            o.status.success(),
            "task {id}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let shard = |i: usize| out.join(format!("shard-{i}"));
    let sizes: Vec<usize> = (0..3)
        .map(|i| {
            results_json(&shard(i))["episodes"]
                .as_array()
                .expect("episodes")
                .len()
        })
        .collect();
    assert!(sizes.iter().all(|&n| n >= 1), "{sizes:?}");
    let merged = out.join("merged");
    let (ok, _, err) = run(&[
        "merge",
        s(&shard(2)),
        s(&shard(0)),
        s(&shard(1)),
        "--out",
        s(&merged),
    ]);
    assert!(ok, "{err}");
    assert_eq!(results_json(&merged), results_json(&whole));
    assert_eq!(
        std::fs::read(merged.join("results.json")).expect("merged"),
        std::fs::read(whole.join("results.json")).expect("whole"),
        "byte for byte"
    );
    let refused = |dirs: &[&std::path::Path], needle: &str| {
        let mut a = vec!["merge"];
        a.extend(dirs.iter().map(|d| s(d)));
        a.extend(["--out", s(&merged)]);
        let (ok, _, err) = run(&a);
        assert!(
            !ok && err.contains(needle) && !err.contains("panicked"),
            "{needle}: {err}"
        );
    };
    refused(&[&shard(0), &shard(1)], "shards missing: 2/3");
    refused(&[&shard(0), &shard(0), &shard(1), &shard(2)], "given twice");
    refused(&[&whole, &shard(0)], "not a shard");
    let other = out.join("other");
    let mut a = vec!["eval", "--quiet", "--shard", "1/3", "--out", s(&other)];
    a.extend(common);
    *a.last_mut().expect("steps") = "50";
    let (ok, _, err) = run(&a);
    assert!(ok, "{err}");
    refused(&[&shard(0), &other, &shard(2)], "its steps differs");
    let (ok, _, err) = run(&["eval", "--shard", "3/3", "--out", s(&out)]);
    assert!(!ok && err.contains("0 <= I < N"), "{err}");
    std::fs::remove_dir_all(&out).ok();
}

/// A folder that holds an evaluation is continued with --resume, cleared
/// with --force, and refused otherwise; the refusal leaves it as it was.
#[test]
fn a_rerun_into_a_used_folder_resumes_starts_over_or_is_refused() {
    let out = tmp("eval-rerun");
    let mut args = floorplan_eval("40");
    args.extend(["--quiet", "--out", s(&out)]);
    let (ok, _, err) = run(&args);
    assert!(ok, "{err}");
    let first = std::fs::read(out.join("results.json")).expect("results");
    let episodes = || {
        std::fs::read_dir(out.join("episodes"))
            .expect("episodes")
            .count()
    };
    let n = episodes();
    // A stray episode of another run, as an interrupted run would leave.
    std::fs::write(out.join("episodes/stray-000.json"), b"{}").expect("write");
    let (ok, _, err) = run(&args);
    assert!(
        !ok && err.contains("--resume") && err.contains("--force"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(out.join("results.json")).expect("kept"),
        first
    );
    assert_eq!(episodes(), n + 1, "nothing deleted on refusal");
    let mut force = args.to_vec();
    force.push("--force");
    let (ok, _, err) = run(&force);
    assert!(ok, "{err}");
    assert_eq!(episodes(), n, "the stray episode went with the old run");
    assert_eq!(
        std::fs::read(out.join("results.json")).expect("again"),
        first
    );
    let mut resume = args.to_vec();
    resume.push("--resume");
    let (ok, _, err) = run(&resume);
    assert!(ok, "{err}");
    assert_eq!(
        std::fs::read(out.join("results.json")).expect("resumed"),
        first
    );
    let mut both = resume.clone();
    both.push("--force");
    assert!(!run(&both).0, "--resume and --force together are refused");
    std::fs::remove_dir_all(&out).ok();
}

/// Where the output is not a terminal (here: a pipe) the progress comes as
/// plain lines instead of a bar; --quiet silences them.
#[test]
fn progress_is_a_plain_line_when_the_output_is_not_a_terminal() {
    let out = tmp("eval-plain-progress");
    let mut args = floorplan_eval("30");
    args.extend(["--out", s(&out)]);
    let o = common::xtask()
        .args(&args)
        .env("LEXO_PROGRESS_SECONDS", "0")
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("frontier on floorplans/test: "))
        .collect();
    assert!(lines.len() >= 2 && lines[0].contains("episodes,"), "{err}");
    let o = common::xtask()
        .args(&args)
        .args(["--quiet", "--force"])
        .env("LEXO_PROGRESS_SECONDS", "0")
        .output()
        .expect("run");
    assert!(!String::from_utf8_lossy(&o.stderr).contains("episodes, "));
    std::fs::remove_dir_all(&out).ok();
}

/// A Habitat PointNav episode file over a folder laid out as Habitat's:
/// its starts in its scenes, found by `scene_id` with leading folders
/// dropped, the Z-up stage turned by its `stage_config.json`.
#[test]
fn a_habitat_episode_file_gives_the_episodes_and_their_starts() {
    use std::io::Write;
    let out = tmp("eval-pointnav");
    // Starts where the agent can stand: the first two seeded starts of
    // each bundled Habitat stage.
    let seeded = out.join("seeded");
    let (ok, _, err) = run(&[
        "eval",
        "--quiet",
        "--dataset",
        "meshes",
        "--episodes-per-scene",
        "2",
        "--steps",
        "1",
        "--out",
        s(&seeded),
    ]);
    assert!(ok, "{err}");
    let r = results_json(&seeded);
    let start_of = |scene: &str| -> Vec<(f64, f64, f64)> {
        r["episodes"]
            .as_array()
            .expect("episodes")
            .iter()
            .filter(|e| e["scene"] == scene)
            .map(|e| {
                let p = &e["start"];
                let f = |k: &str| p[k].as_f64().expect("number");
                (f("x"), f("z"), f("yaw"))
            })
            .collect()
    };
    let room = start_of("habitat-simple-room");
    let floor = start_of("habitat-stage-floor1");
    assert_eq!((room.len(), floor.len()), (2, 2));
    // Habitat's layout: data/scene_datasets/<dataset>/...
    let root = out.join("scene_datasets");
    let stages = root.join("test-assets/stages");
    std::fs::create_dir_all(&stages).expect("mkdir");
    let meshes = xtask::workspace_root().join("data/scenes/meshes");
    for f in ["simple_room.glb", "stage_floor1.glb"] {
        std::fs::copy(meshes.join(f), stages.join(f)).expect("copy");
    }
    std::fs::write(
        stages.join("simple_room.stage_config.json"),
        r#"{"render_asset": "simple_room.glb", "up": [0, 0, 1], "front": [0, 1, 0]}"#,
    )
    .expect("stage config");
    // Rotation of `yaw` about +Y (our yaw: 0 looks along -Z, + turns left).
    let episode = |id: usize, scene: &str, (x, z, yaw): (f64, f64, f64)| {
        let (sn, cs) = (yaw / 2.0).sin_cos();
        format!(
            r#"{{"episode_id": "{id}", "scene_id": "{scene}", "start_position": [{x}, 0.0, {z}], "start_rotation": [0.0, {sn}, 0.0, {cs}], "goals": []}}"#
        )
    };
    let room_id = "data/scene_datasets/test-assets/stages/simple_room.glb";
    let floor_id = "test-assets/stages/stage_floor1.glb";
    let eps = [
        episode(0, room_id, room[0]),
        episode(1, floor_id, floor[0]),
        episode(2, room_id, room[1]),
        episode(3, floor_id, floor[1]),
    ];
    let write_file = |name: &str, eps: &[String]| {
        let path = out.join(name);
        let json = format!(r#"{{"episodes": [{}]}}"#, eps.join(", "));
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        gz.write_all(json.as_bytes()).expect("gzip");
        std::fs::write(&path, gz.finish().expect("gzip")).expect("write");
        path
    };
    let file = write_file("val.json.gz", &eps);
    let eval = |file: &std::path::Path, dir: &str, extra: &[&str]| {
        let o = out.join(dir);
        let mut a = vec![
            "eval",
            "--quiet",
            "--method",
            "frontier",
            "--scenes",
            s(&root),
            "--episodes",
            s(file),
            "--steps",
            "40",
            "--force",
            "--out",
            s(&o),
        ];
        a.extend(extra);
        let (ok, _, err) = run(&a);
        (ok, err, o)
    };
    let (ok, err, o) = eval(&file, "all", &[]);
    assert!(ok, "{err}");
    let got = results_json(&o);
    assert_eq!(got["dataset"], "scene_datasets-val");
    let eps_out = got["episodes"].as_array().expect("episodes");
    assert_eq!(eps_out.len(), 4);
    for (scene, want) in [("simple_room", &room), ("stage_floor1", &floor)] {
        for (i, w) in want.iter().enumerate() {
            let e = eps_out
                .iter()
                .find(|e| e["scene"] == scene && e["index"] == i)
                .unwrap_or_else(|| panic!("{scene} {i} missing"));
            let p = &e["start"];
            let f = |k: &str| p[k].as_f64().expect("number");
            // The seeded starts are cell centres on the floor: kept as given.
            assert!(
                (f("x") - w.0).abs() < 1e-6 && (f("z") - w.1).abs() < 1e-6,
                "{p} vs {w:?}"
            );
            let dyaw = (f("yaw") - w.2).abs();
            assert!(
                dyaw.min(std::f64::consts::TAU - dyaw) < 1e-5,
                "{p} vs {w:?}"
            );
            let cov = e["coverage"].as_array().expect("coverage");
            assert_eq!(cov.len(), 40);
            assert!(cov[39].as_f64().expect("number") > 0.0, "{scene} {i}");
        }
    }
    // --episodes-per-scene takes the first starts of each scene.
    let (ok, err, o) = eval(&file, "one", &["--episodes-per-scene", "1"]);
    assert!(ok, "{err}");
    let one = results_json(&o);
    let idx: Vec<(String, u64)> = one["episodes"]
        .as_array()
        .expect("episodes")
        .iter()
        .map(|e| {
            (
                e["scene"].as_str().expect("scene").into(),
                e["index"].as_u64().expect("index"),
            )
        })
        .collect();
    assert_eq!(idx, [("simple_room".into(), 0), ("stage_floor1".into(), 0)]);
    // Without its stage config the room is read Y up: its floor is a wall,
    // and the start is refused, naming the file and the episode.
    std::fs::remove_file(stages.join("simple_room.stage_config.json")).expect("rm");
    let (ok, err, _) = eval(&file, "yup", &[]);
    assert!(
        !ok && err.contains("val.json.gz")
            && err.contains("episodes[0]")
            && err.contains("navigable floor")
            && !err.contains("panicked"),
        "{err}"
    );
    // --up z gives it back.
    let (ok, err, _) = eval(&file, "upz", &["--up", "z", "--episodes-per-scene", "1"]);
    // stage_floor1 is Y up: read as Z up, it has no floor, which is named.
    assert!(
        !ok && err.contains("stage_floor1")
            && err.contains("no navigable floor")
            && !err.contains("panicked"),
        "{err}"
    );
    // A scene the folder does not hold is named with the paths tried.
    let bad = write_file("bad.json.gz", &[episode(0, "gibson/Nowhere.glb", room[0])]);
    let (ok, err, _) = eval(&bad, "bad", &[]);
    assert!(
        !ok && err.contains("bad.json.gz")
            && err.contains("episodes[0].scene_id `gibson/Nowhere.glb`")
            && err.contains("no such file"),
        "{err}"
    );
    // The paper's splits check their scene count.
    let (ok, _, err) = run(&[
        "eval",
        "--scenes",
        s(&out),
        "--paper-split",
        "gibson-val",
        "--out",
        s(&out.join("paper")),
    ]);
    assert!(
        !ok && err.contains("val.json.gz") && !err.contains("panicked"),
        "{err}"
    );
    let (ok, _, err) = run(&[
        "eval",
        "--scenes",
        s(&out),
        "--paper-split",
        "gibson-test",
        "--out",
        s(&out.join("paper")),
    ]);
    assert!(!ok && err.contains("known: gibson-val, mp3d-test"), "{err}");
    std::fs::remove_dir_all(&out).ok();
}
