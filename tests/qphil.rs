//! QPHIL end to end through the `qphil` binary at CI size: collect a small point-maze
//! dataset, train the four stages, evaluate over 200 random pairs, resume and rerun
//! stages, draw the token map, and refuse broken checkpoints.

use std::path::Path;
use std::process::Command;

fn qphil(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qphil")).args(args).output().expect("run qphil");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("qphil-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn qphil_learns_pointmaze_medium_at_ci_size() {
    let dir = temp_dir("e2e");
    let data = dir.join("pm.npz");
    let (ok, _, err) = qphil(&[
        "collect",
        "pointmaze-medium",
        "--style",
        "diverse",
        "--episodes",
        "300",
        "--seed",
        "0",
        "--out",
        s(&data),
    ]);
    assert!(ok, "{err}");
    let ckpt = dir.join("agent");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/qphil-ci.toml");
    let t0 = std::time::Instant::now();
    let (ok, out, err) =
        qphil(&["train", "qphil", "--dataset", s(&data), "--out", s(&ckpt), "--config", config, "--seed", "0"]);
    assert!(ok, "{out}\n{err}");
    eprintln!("trained in {:.0} s", t0.elapsed().as_secs_f64());
    assert!(out.contains("stitching: 300 sequences before"), "{out}");
    for f in [
        "tokenizer.safetensors",
        "planner.safetensors",
        "landmark_policy.safetensors",
        "goal_policy.safetensors",
        "config.toml",
        "metrics.csv",
    ] {
        assert!(ckpt.join(f).exists(), "{f} missing");
    }
    let metrics = std::fs::read_to_string(ckpt.join("metrics.csv")).unwrap();
    for m in [
        "tokenizer,2000,codes_used",
        "planner,800,next_token_accuracy",
        "landmark_policy,6000,value/loss",
        "landmark_policy,6000,value/v_mean",
        "goal_policy,4000,actor/loss",
        "goal_policy,4000,actor/adv",
        "goal_policy,4000,actor/bc_log_prob",
    ] {
        assert!(metrics.contains(m), "metrics.csv lacks {m}");
    }

    // 200 random pairs: at least 80% success.
    let results = dir.join("results.json");
    let (ok, out, err) = qphil(&[
        "eval",
        "--checkpoint",
        s(&ckpt),
        "--env",
        "pointmaze-medium",
        "--pairs",
        "200",
        "--seed",
        "1",
        "--out",
        s(&results),
    ]);
    assert!(ok, "{out}\n{err}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&results).unwrap()).unwrap();
    let rate = r["success_rate"].as_f64().unwrap();
    eprintln!("success {rate}, diagnostics {}", r["diagnostics"]);
    assert!(rate >= 0.8, "success {rate} over 200 pairs; diagnostics {}", r["diagnostics"]);
    let e = &r["episodes"][0];
    for k in ["task_id", "start", "goal", "success", "steps", "final_distance"] {
        assert!(!e[k].is_null(), "episode field {k}");
    }
    assert!(e["plan"]["landmarks"].as_array().is_some_and(|p| !p.is_empty()), "{e}");
    assert!(e["plan"]["landmarks_reached"].is_array(), "the landmarks reached, in order: {e}");
    assert!(e["plan"]["final_landmark"].is_u64(), "the agent's landmark at the end: {e}");
    assert!(r["diagnostics"]["failures_on_the_way_off_plan"].is_u64(), "{}", r["diagnostics"]);
    assert!(r["diagnostics"]["plan_validity"].as_f64().unwrap() > 0.8, "{}", r["diagnostics"]);

    // The same evaluation through two worker processes gives the same episodes: both paths
    // share the schedule, the commands and the stepping code.
    let via_workers = dir.join("workers.json");
    let (ok, _, err) = qphil(&[
        "eval",
        "--checkpoint",
        s(&ckpt),
        "--env",
        "pointmaze-medium",
        "--pairs",
        "200",
        "--seed",
        "1",
        "--workers",
        "2",
        "--envs-per-worker",
        "8",
        "--out",
        s(&via_workers),
    ]);
    assert!(ok, "{err}");
    let w: serde_json::Value = serde_json::from_slice(&std::fs::read(&via_workers).unwrap()).unwrap();
    assert_eq!(w["success_rate"].as_f64().unwrap(), rate, "workers vs in process");
    assert_eq!(w["episodes"], r["episodes"], "the same episodes, plans included");

    // Sampled replanning draws from one stream per task, so it gives the same episodes in
    // process and through workers, task for task.
    let episodes = |f: &Path| -> Vec<String> {
        let r: serde_json::Value = serde_json::from_slice(&std::fs::read(f).unwrap()).unwrap();
        let mut v: Vec<String> = r["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| format!("{} {} {} {}", e["task_id"], e["success"], e["steps"], e["plan"]))
            .collect();
        v.sort();
        v
    };
    let (one, two) = (dir.join("replan-in-process.json"), dir.join("replan-workers.json"));
    let (ok, _, err) = qphil(&[
        "eval",
        "--checkpoint",
        s(&ckpt),
        "--env",
        "pointmaze-medium",
        "--pairs",
        "100",
        "--seed",
        "2",
        "--replan",
        "10",
        "--out",
        s(&one),
    ]);
    assert!(ok, "{err}");
    let (ok, _, err) = qphil(&[
        "eval",
        "--checkpoint",
        s(&ckpt),
        "--env",
        "pointmaze-medium",
        "--pairs",
        "100",
        "--seed",
        "2",
        "--replan",
        "10",
        "--workers",
        "2",
        "--envs-per-worker",
        "3",
        "--out",
        s(&two),
    ]);
    assert!(ok, "{err}");
    let (a, b) = (episodes(&one), episodes(&two));
    assert_eq!(a.len(), 100);
    let replanned = a.iter().filter(|e| !e.contains("\"replans\":0")).count();
    assert!(replanned > 0, "no episode replanned, so the comparison checks nothing: {}", a[0]);
    eprintln!("{replanned} of 100 episodes replanned");
    let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
    assert_eq!(differ, 0, "{differ} of 100 episodes differ between in process and 2 workers x 3 envs with --replan 10");

    // The token map and the results with plans.
    let png = dir.join("tokens.png");
    let (ok, out, err) = qphil(&[
        "render",
        "pointmaze-medium",
        "--tokens",
        s(&ckpt),
        "--results",
        s(&results),
        "--plans",
        "5",
        "--out",
        s(&png),
    ]);
    assert!(ok && png.exists(), "{out}{err}");

    // --resume keeps every stage; a rerun of one stage needs the earlier ones.
    let (ok, out, err) =
        qphil(&["train", "qphil", "--dataset", s(&data), "--out", s(&ckpt), "--config", config, "--resume"]);
    assert!(ok, "{err}");
    assert_eq!(out.matches("kept from an earlier run").count(), 4, "{out}");
    let (ok, _, err) = qphil(&["train", "qphil", "--dataset", s(&data), "--out", s(&ckpt), "--config", config]);
    assert!(!ok && err.contains("already holds checkpoints"), "{err}");

    // Gateway goals for the landmark policy, on a run whose tokenizer checkpoint predates
    // gateways: --resume adds them from the data (nothing else of the tokenizer changes) and
    // retrains the landmark policy alone; the agent evaluates; without gateways it is refused.
    let gw = dir.join("agent-gateway");
    std::fs::create_dir_all(&gw).unwrap();
    for f in std::fs::read_dir(&ckpt).unwrap() {
        let f = f.unwrap().path();
        if f.is_file() {
            std::fs::copy(&f, gw.join(f.file_name().unwrap())).unwrap();
        }
    }
    let tokenizer = gw.join("tokenizer.safetensors");
    let with_gateways = learner::landmarks::Landmarks::from_bytes(&std::fs::read(&tokenizer).unwrap()).unwrap();
    assert!(with_gateways.map.has_gateways() && !with_gateways.map.edges.is_empty());
    let mut old = with_gateways.clone();
    old.map.gateways.clear();
    std::fs::write(&tokenizer, old.to_bytes()).unwrap();
    let gw_config = dir.join("gateway.toml");
    std::fs::write(&gw_config, format!("landmark_goal = \"gateway\"\n{}", std::fs::read_to_string(config).unwrap()))
        .unwrap();
    let (ok, out, err) =
        qphil(&["train", "qphil", "--dataset", s(&data), "--out", s(&gw), "--config", s(&gw_config), "--resume"]);
    assert!(ok, "{out}\n{err}");
    assert!(out.contains("gateways added to the kept checkpoint"), "{out}");
    assert_eq!(out.matches("kept from an earlier run").count(), 3, "the landmark policy alone retrains: {out}");
    let upgraded = learner::landmarks::Landmarks::from_bytes(&std::fs::read(&tokenizer).unwrap()).unwrap();
    assert_eq!(upgraded.map, with_gateways.map, "the gateways of the data, the rest as it was");
    assert_ne!(
        std::fs::read(gw.join("landmark_policy.safetensors")).unwrap(),
        std::fs::read(ckpt.join("landmark_policy.safetensors")).unwrap()
    );
    let gw_eval = |out: &Path| {
        qphil(&[
            "eval",
            "--checkpoint",
            s(&gw),
            "--env",
            "pointmaze-medium",
            "--pairs",
            "20",
            "--seed",
            "1",
            "--out",
            s(out),
        ])
    };
    let (ok, out, err) = gw_eval(&dir.join("gateway.json"));
    assert!(ok, "{out}\n{err}");
    std::fs::write(&tokenizer, old.to_bytes()).unwrap();
    let (ok, _, err) = gw_eval(&dir.join("gateway-old.json"));
    assert!(!ok && err.contains("trained toward gateways") && err.contains("--resume"), "{err}");

    // The folder records its kind.
    let kind_file = ckpt.join("agent.json");
    assert_eq!(std::fs::read_to_string(&kind_file).unwrap(), "{\"kind\":\"qphil\"}\n");
    let eval_to = |out: &str| {
        qphil(&["eval", "--checkpoint", s(&ckpt), "--env", "pointmaze-medium", "--pairs", "3", "--out", out])
    };
    let x = dir.join("x.json");
    // A folder of an unknown kind is refused, naming the kinds there are; one without a kind
    // file (written before it existed) is QPHIL's.
    std::fs::write(&kind_file, "{\"kind\": \"nope\"}").unwrap();
    let (ok, _, err) = eval_to(s(&x));
    assert!(!ok && err.contains("agent kind `nope`") && err.contains("qphil"), "{err}");
    let (ok, _, err) = qphil(&["train", "qphil", "--dataset", s(&data), "--out", s(&ckpt), "--resume"]);
    assert!(!ok && err.contains("holds a `nope` run"), "{err}");
    std::fs::remove_file(&kind_file).unwrap();
    let (ok, _, err) = eval_to(s(&x));
    assert!(ok, "{err}");

    // A truncated checkpoint is refused with the file named.
    let planner = ckpt.join("planner.safetensors");
    let bytes = std::fs::read(&planner).unwrap();
    std::fs::write(&planner, &bytes[..bytes.len() - 100]).unwrap();
    let (ok, _, err) = qphil(&[
        "eval",
        "--checkpoint",
        s(&ckpt),
        "--env",
        "pointmaze-medium",
        "--pairs",
        "5",
        "--out",
        s(&dir.join("x.json")),
    ]);
    assert!(!ok && err.contains("planner.safetensors") && err.contains("truncated"), "{err}");
    // A checkpoint of another embodiment is refused.
    std::fs::write(&planner, &bytes).unwrap();
    let (ok, _, err) = qphil(&[
        "eval",
        "--checkpoint",
        s(&ckpt),
        "--env",
        "antmaze-medium",
        "--pairs",
        "5",
        "--out",
        s(&dir.join("x.json")),
    ]);
    assert!(!ok && err.contains("trained on 4-d states"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn train_refuses_bad_settings() {
    let dir = temp_dir("bad");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[planner]\nstepz = 3\n").unwrap();
    let (ok, _, err) =
        qphil(&["train", "qphil", "--dataset", "nope.npz", "--out", s(&dir.join("o")), "--config", s(&cfg)]);
    assert!(!ok && err.contains("stepz"), "{err}");
    // A reach the agent cannot act with is refused before any training, not at evaluation.
    std::fs::write(&cfg, "[agent]\napproach_step = -1.0\n").unwrap();
    let (ok, _, err) =
        qphil(&["train", "qphil", "--dataset", "nope.npz", "--out", s(&dir.join("o")), "--config", s(&cfg)]);
    assert!(!ok && err.contains("approach_step") && !err.contains("nope.npz"), "{err}");
    let (ok, _, err) =
        qphil(&["train", "qphil", "--dataset", "nope.npz", "--out", s(&dir.join("o")), "--stage", "plannr"]);
    assert!(!ok && err.contains("plannr"), "{err}");
    let (ok, out, _) = qphil(&["train", "qphil", "--dataset", "x", "--out", "y", "--print-config"]);
    assert!(ok && out.contains("[planner]") && out.contains("contrastive"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_retrained_tokenizer_retrains_the_stages_that_learn_from_its_tokens() {
    let dir = temp_dir("retokenize");
    let data = dir.join("um.npz");
    let (ok, _, err) = qphil(&[
        "collect",
        "pointmaze-umaze",
        "--style",
        "diverse",
        "--episodes",
        "20",
        "--steps",
        "200",
        "--out",
        s(&data),
    ]);
    assert!(ok, "{err}");
    let tiny = "[tokenizer.vq]\ncodes = 8\nsteps = 40\n[planner]\nsteps = 10\n\
                [landmark_policy]\nsteps = 20\nhidden = [16]\n[goal_policy.iql]\nsteps = 20\nhidden = [16]\n";
    let (cfg, changed) = (dir.join("tiny.toml"), dir.join("changed.toml"));
    std::fs::write(&cfg, tiny).unwrap();
    std::fs::write(&changed, tiny.replace("steps = 40", "steps = 60")).unwrap();
    let ckpt = dir.join("agent");
    let train = |config: &Path, resume: bool| {
        let mut args = vec!["train", "qphil", "--dataset", s(&data), "--out", s(&ckpt), "--config", s(config)];
        if resume {
            args.push("--resume");
        }
        let (ok, out, err) = qphil(&args);
        assert!(ok, "{out}\n{err}");
        out
    };
    train(&cfg, false);
    let out = train(&changed, true);
    assert_eq!(out.matches("kept from an earlier run").count(), 1, "the goal policy alone is kept: {out}");
    assert_eq!(out.matches("trained anew, as the tokenizer was").count(), 2, "{out}");
    let out = train(&changed, true);
    assert_eq!(out.matches("kept from an earlier run").count(), 4, "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}
