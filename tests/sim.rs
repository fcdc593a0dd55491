//! The MuJoCo suite end to end: `collect` demonstrations and rollouts, label and train a
//! tiny run on them, `eval sim` the selector with its trained planner and a baseline, an
//! interrupted evaluation resumes without redoing episodes, shards merge, and mistakes are
//! one-line errors.

use std::path::Path;

mod common;
use common::{copy_dir, ok, sparkvla, train_mini_args};
use sparkvla_data::lock::OutputLock;

fn collect(dir: &Path, name: &str, split: &str, kind: &str, episodes: &str) -> String {
    let out = dir.join(name).display().to_string();
    let printed = ok(&[
        "collect",
        "--split",
        split,
        "--kind",
        kind,
        "--episodes",
        episodes,
        "--out",
        &out,
        "--workers",
        "2",
    ]);
    assert!(printed.contains(&format!("collected {episodes} {kind} episodes")), "{printed}");
    out
}

fn lines(path: &Path) -> usize {
    std::fs::read_to_string(path).unwrap().lines().count()
}

#[test]
fn collect_train_and_evaluate_in_the_simulator_with_resume_and_merge() {
    let dir = tempfile::tempdir().unwrap();
    let demos = collect(dir.path(), "demos", "train", "demo", "4");
    let rollouts = collect(dir.path(), "rollouts", "train", "rollout", "4");
    let labels = dir.path().join("labels").display().to_string();
    let printed = ok(&[
        "labels",
        "build",
        "--dataset",
        &demos,
        "--dataset",
        &rollouts,
        "--out",
        &labels,
        "--config",
        "configs/labels.toml",
    ]);
    assert!(printed.contains("from 8 records of 2 datasets"), "{printed}");

    let run = dir.path().join("run");
    let sets = [
        format!("data.labels={labels}"),
        "data.validation=".to_string(),
        format!("train.run_dir={}", run.display()),
        "train.pretrain.steps=2".into(),
        "train.pretrain.batch=4".into(),
        "train.pretrain.warmup=1".into(),
        "train.planner.steps=2".into(),
        "train.planner.batch=4".into(),
        "train.planner.warmup=1".into(),
        "train.selector.steps=2".into(),
        "train.selector.batch=4".into(),
        "train.selector.warmup=1".into(),
        // The simulator state `collect` records, as an auxiliary target of both phases
        // before the selector.
        "train.pretrain.environment_weight=1".into(),
        "train.planner.environment_weight=1".into(),
        // Half the planner's rows ask where an object is, answered from that state.
        "train.planner.question_share=0.5".into(),
        "train.planner.scene_questions=configs/scene.robocerebra-mini.toml".into(),
    ];
    let args = train_mini_args(&sets);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    // The planner's head sits beside its weights, which stay the planner alone: the
    // selector phase above loaded them as a plain planner.
    let planner_checkpoint = run.join("planner/checkpoints/step-0000002");
    assert!(planner_checkpoint.join("environment_head.safetensors").is_file());
    // The run's vocabulary holds the questions' and answers' words.
    let tokenizer: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("tokenizer.json")).unwrap()).unwrap();
    for word in ["where", "is", "hand", "table", "compartment"] {
        assert!(tokenizer["model"]["vocab"].get(word).is_some(), "{word} is not in the vocabulary");
    }

    // The selector with its trained planner on two conditions, one case each.
    let eval = dir.path().join("eval");
    let eval_str = eval.display().to_string();
    let run_str = run.display().to_string();
    let sim_args = [
        "eval",
        "sim",
        "--checkpoint",
        &run_str,
        "--conditions",
        "ideal,mix",
        "--cases",
        "1",
        "--out",
        &eval_str,
        "--workers",
        "2",
    ];
    let printed = ok(&sim_args);
    assert!(
        printed
            .contains("| Policy | Ideal | Dyn. Rand. | Dyn. Obs. | Mem. Expl. | Mem. Exec. | Mix | Avg. |"),
        "{printed}"
    );
    assert!(printed.contains("eval sim: 2 episodes run, 0 resumed"), "{printed}");
    let results = eval.join("results.jsonl");
    assert_eq!(lines(&results), 2);
    let text = std::fs::read_to_string(&results).unwrap();
    for line in text.lines() {
        let result: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(result["policy"], "selector");
        assert!(result.get("error").is_none(), "{line}");
        assert!(!result["decisions"].as_array().unwrap().is_empty());
        // The timeline cases keep the selector's softmax over [STOP, 1..50].
        assert_eq!(result["decisions"][0]["softmax"].as_array().unwrap().len(), 51);
    }
    for file in [
        "report.md",
        "report.json",
        "prefix-lengths-selector.svg",
        "timeline-selector-ideal-case0-rollout0.svg",
    ] {
        assert!(eval.join(file).exists(), "{file} missing");
    }

    // An interruption that cut the last line: that episode is redone, the other is kept.
    let mut cut = text.lines().next().unwrap().to_string();
    cut.push('\n');
    cut.push_str(&text.lines().nth(1).unwrap()[..40]);
    std::fs::write(&results, cut).unwrap();
    let printed = ok(&sim_args);
    assert!(printed.contains("eval sim: 1 episodes run, 1 resumed"), "{printed}");
    assert_eq!(lines(&results), 2);
    let printed = ok(&sim_args);
    assert!(printed.contains("eval sim: 0 episodes run, 2 resumed"), "{printed}");

    // Other settings into the same directory are refused rather than mixed.
    let mut other = sim_args.to_vec();
    other[7] = "2";
    let out = sparkvla(&other);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("other settings"));

    // A baseline in two shards, merged with the selector's results into one table.
    let mut shards = Vec::new();
    for shard in ["0/2", "1/2"] {
        let out = dir.path().join(format!("fixed-{}", &shard[..1])).display().to_string();
        ok(&[
            "eval",
            "sim",
            "--baseline",
            "fixed-10-oracle",
            "--conditions",
            "ideal,mix",
            "--cases",
            "1",
            "--out",
            &out,
            "--shard",
            shard,
            "--workers",
            "1",
        ]);
        shards.push(out);
    }

    // The stop-head baseline: the same planner and labels, the stop-head objective.
    let head = dir.path().join("head");
    let head_sets: Vec<String> = sets
        .iter()
        .filter(|s| !s.starts_with("train.run_dir"))
        .cloned()
        .chain([
            format!("train.run_dir={}", head.display()),
            "train.phases=[\"selector\"]".into(),
            format!("train.selector.planner={}", run.join("planner").display()),
            "train.selector.objective=stop-head".into(),
        ])
        .collect();
    let args = train_mini_args(&head_sets);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let head_str = head.display().to_string();
    let head_eval = dir.path().join("head-eval").display().to_string();
    let base = ["eval", "sim", "--conditions", "ideal,mix", "--cases", "1", "--workers", "1", "--checkpoint"];
    let printed =
        ok(&[&base[..], &[&head_str, "--baseline", "fixed-10-stop-head", "--out", &head_eval]].concat());
    assert!(printed.contains("| fixed-10-stop-head |"), "{printed}");
    // A checkpoint of the other objective is refused, both ways.
    let wrong = dir.path().join("wrong").display().to_string();
    for (checkpoint, baseline) in [(&run_str, "fixed-10-stop-head"), (&head_str, "selector")] {
        let out =
            sparkvla(&[&base[..], &[checkpoint.as_str(), "--baseline", baseline, "--out", &wrong]].concat());
        assert!(String::from_utf8_lossy(&out.stderr).contains("train.selector.objective"), "{baseline}");
    }

    let merged = dir.path().join("merged").display().to_string();
    let printed =
        ok(&["eval", "merge", "--inputs", &eval_str, &shards[0], &shards[1], &head_eval, "--out", &merged]);
    assert!(printed.contains("eval merge: 6 episodes (all 6 the settings call for)"), "{printed}");
    assert!(printed.contains("| fixed-10-oracle |") && printed.contains("| selector |"), "{printed}");

    // The selector as a policy bundle, and the run moved to another path: each evaluates
    // as the run did where it was trained, decision for decision.
    let policy = dir.path().join("policy").display().to_string();
    let printed = ok(&["export", "--checkpoint", &run_str, "--out", &policy]);
    assert!(printed.contains("policy.json"), "{printed}");
    let moved = dir.path().join("moved").join("run");
    std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
    std::fs::rename(&run, &moved).unwrap();
    let moved_str = moved.display().to_string();
    let expected = decisions(&eval);
    for (flag, source, name) in
        [("--policy", &policy, "from-bundle"), ("--checkpoint", &moved_str, "from-moved-run")]
    {
        let out = dir.path().join(name);
        let out_str = out.display().to_string();
        let mut args = sim_args.to_vec();
        args[2] = flag;
        args[3] = source;
        args[9] = &out_str;
        ok(&args);
        assert_eq!(decisions(&out), expected, "{name}");
    }

    // The same episodes with the models behind `sparkvla serve`: the loop here, the models
    // there, the same decisions.
    let mut server = std::process::Command::new(env!("CARGO_BIN_EXE_sparkvla"))
        .args(["serve", "--policy", &policy, "--port", "0", "--workers", "1"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(server.stdout.take().unwrap()), &mut line)
        .unwrap();
    let url =
        format!("ws://{}", line.split("ws://").nth(1).and_then(|l| l.split_whitespace().next()).unwrap());
    let remote = dir.path().join("from-server").display().to_string();
    let mut args = sim_args.to_vec();
    args.splice(2..4, ["--remote", url.as_str()]);
    args[9] = &remote;
    let outcome = sparkvla(&args);
    server.kill().unwrap();
    server.wait().unwrap();
    assert!(outcome.status.success(), "{}", String::from_utf8_lossy(&outcome.stderr));
    assert_eq!(decisions(Path::new(&remote)), expected, "through the server");
}

/// Each episode's decisions and outcome, by condition and case.
fn decisions(eval: &Path) -> Vec<(String, u64, serde_json::Value, serde_json::Value)> {
    let text = std::fs::read_to_string(eval.join("results.jsonl")).unwrap();
    let mut rows: Vec<_> = text
        .lines()
        .map(|line| {
            let r: serde_json::Value = serde_json::from_str(line).unwrap();
            (
                r["condition"].as_str().unwrap().to_owned(),
                r["case"].as_u64().unwrap(),
                r["decisions"].clone(),
                r["success"].clone(),
            )
        })
        .collect();
    rows.sort_by(|a, b| (&a.0, a.1).cmp(&(&b.0, b.1)));
    rows
}

/// The baseline that needs no model, on `cases` ideal cases, as shard `shard` into `out`.
fn oracle_args<'a>(cases: &'a str, shard: &'a str, out: &'a str) -> Vec<&'a str> {
    let at = ["--conditions", "ideal", "--cases", cases, "--shard", shard, "--out", out, "--workers", "1"];
    [&["eval", "sim", "--baseline", "fixed-10-oracle"][..], &at[..]].concat()
}

#[test]
fn one_writer_per_directory_and_merges_that_refuse_what_does_not_belong_together() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).display().to_string();
    let (a, b, all) = (path("a"), path("b"), path("all"));
    ok(&oracle_args("2", "0/2", &a));
    ok(&oracle_args("2", "1/2", &b));
    let merge = |inputs: &[&str], extra: &[&str]| {
        let args = [&["eval", "merge", "--out", &all, "--inputs"][..], inputs, extra].concat();
        sparkvla(&args)
    };
    let refused = |out: std::process::Output, expected: &str| {
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!out.status.success() && stderr.contains(expected), "{stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    };

    // A missing shard: refused, or published marked partial.
    refused(
        merge(&[&a], &[]),
        "1 of 2 episodes are missing from the inputs (first: fixed-10-oracle ideal case 1 rollout 0)",
    );
    assert!(!Path::new(&all).join("results.jsonl").exists());
    let out = merge(&[&a], &["--allow-partial"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("partial: 1 of 2 episodes"));
    let report = std::fs::read_to_string(Path::new(&all).join("report.md")).unwrap();
    assert!(report.contains("partial: 1 of 2 episodes"), "{report}");
    let out = merge(&[&a, &b], &[]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("eval merge: 2 episodes (all 2"));
    // A merged folder merges again; a shard folder that never started counts as missing.
    let again = path("again");
    let out = sparkvla(&["eval", "merge", "--out", &again, "--inputs", &all]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("eval merge: 2 episodes (all 2"), "{out:?}");
    let never = path("never-started");
    refused(merge(&[&a, &never], &[]), "holds no eval-settings.json");
    let out = merge(&[&a, &never], &["--allow-partial"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("partial: 1 of 2 episodes"), "{out:?}");
    let out = merge(&[&a, &b], &[]);
    assert!(out.status.success());

    // Inputs run with other settings: refused, naming the key.
    let other = dir.path().join("other");
    copy_dir(Path::new(&b), &other);
    let settings = other.join("eval-settings.json");
    let text = std::fs::read_to_string(&settings).unwrap().replace("\"cases\": 2", "\"cases\": 3");
    std::fs::write(&settings, text).unwrap();
    refused(merge(&[&a, other.to_str().unwrap()], &[]), "different `cases` (2 against 3)");

    // While another process holds `b` (here this test, standing for a running `eval sim`),
    // a second evaluation into it is refused at once, naming the holder, and a merge reads
    // only its complete lines and leaves its file as it is.
    let held = OutputLock::directory(Path::new(&b)).unwrap();
    refused(sparkvla(&oracle_args("2", "1/2", &b)), &format!("another process (pid {})", std::process::id()));
    let results = Path::new(&b).join("results.jsonl");
    let mut text = std::fs::read(&results).unwrap();
    let cut = text.len();
    text.extend_from_slice(&text[..40].to_vec());
    std::fs::write(&results, &text).unwrap();
    let out = merge(&[&a, &b], &[]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("eval merge: 2 episodes (all 2"), "{out:?}");
    assert_eq!(std::fs::read(&results).unwrap(), text, "a merge never changes its inputs");
    // Once the holder is gone the next evaluation takes over and cuts the unfinished line.
    drop(held);
    assert!(ok(&oracle_args("2", "1/2", &b)).contains("0 episodes run, 1 resumed"));
    assert_eq!(std::fs::read(&results).unwrap().len(), cut);

    // Two real evaluations: while the first runs, the second is refused naming its pid, and
    // a merge reads the running one's complete lines without touching its file.
    let (long, long_str) = (dir.path().join("long"), path("long"));
    let mut first = std::process::Command::new(env!("CARGO_BIN_EXE_sparkvla"))
        .args(oracle_args("40", "0/1", &long_str))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let long_results = long.join("results.jsonl");
    let began = std::time::Instant::now();
    while std::fs::read(&long_results).map_or(true, |r| r.is_empty()) {
        assert!(began.elapsed().as_secs() < 120, "the first evaluation never wrote a result");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    refused(sparkvla(&oracle_args("40", "0/1", &long_str)), &format!("another process (pid {})", first.id()));
    let before = std::fs::read(&long_results).unwrap();
    let out = merge(&[&long_str], &["--allow-partial"]);
    let after = std::fs::read(&long_results).unwrap();
    let still_running = first.try_wait().unwrap().is_none();
    first.kill().unwrap();
    first.wait().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(after.starts_with(&before), "the running shard's file was changed");
    let merged = std::fs::read_to_string(Path::new(&all).join("results.jsonl")).unwrap();
    assert!(merged.lines().count() >= before.iter().filter(|&&b| b == b'\n').count());
    assert!(still_running, "the first evaluation finished before the merge; give it more cases");
}

/// A results file's episodes without their timings, sorted.
fn outcomes(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("results.jsonl")).unwrap();
    let mut rows: Vec<String> = text
        .lines()
        .map(|line| {
            let mut value: serde_json::Value = serde_json::from_str(line).unwrap();
            value.as_object_mut().unwrap().remove("decision_seconds");
            value.to_string()
        })
        .collect();
    rows.sort();
    rows
}

#[test]
fn a_slurm_array_of_shards_and_its_merge_give_the_table_of_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let eval_args = "--baseline fixed-10-oracle --conditions ideal,mix --cases 2";
    let single = dir.path().join("single");
    let args: Vec<&str> = eval_args.split(' ').collect();
    ok(&[&["eval", "sim"][..], &args, &["--out", single.to_str().unwrap()]].concat());

    // The array's tasks as parallel processes, with the variables Slurm sets.
    let out = dir.path().join("array");
    let script = |name: &str, vars: &[(&str, String)]| {
        let mut command = std::process::Command::new("bash");
        command.arg(format!("scripts/slurm/{name}")).env("SPARKVLA_BIN", env!("CARGO_BIN_EXE_sparkvla"));
        command.env("OUT", &out).env("SLURM_CPUS_PER_TASK", "1");
        for (key, value) in vars {
            command.env(key, value);
        }
        command.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped());
        command
    };
    let tasks: Vec<_> = (0..3)
        .map(|i| {
            script(
                "eval-array.sbatch",
                &[
                    ("EVAL_ARGS", eval_args.into()),
                    ("SLURM_ARRAY_TASK_ID", i.to_string()),
                    ("SLURM_ARRAY_TASK_COUNT", "3".into()),
                ],
            )
            .spawn()
            .unwrap()
        })
        .collect();
    for task in tasks {
        let done = task.wait_with_output().unwrap();
        assert!(done.status.success(), "{}", String::from_utf8_lossy(&done.stderr));
    }
    let merged = script("eval-merge.sbatch", &[("SHARDS", "3".into())]).output().unwrap();
    assert!(merged.status.success(), "{}", String::from_utf8_lossy(&merged.stderr));
    assert_eq!(outcomes(&out.join("merged")), outcomes(&single));
    let table = |dir: &Path| -> Vec<String> {
        let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
        report.lines().filter(|l| l.starts_with("| fixed-10-oracle |")).map(String::from).collect()
    };
    assert!(!table(&single).is_empty());
    assert_eq!(table(&out.join("merged")), table(&single));

    // A task numbered outside 0..n is refused, naming the numbering.
    let wrong = script(
        "eval-array.sbatch",
        &[
            ("EVAL_ARGS", eval_args.into()),
            ("SLURM_ARRAY_TASK_ID", "3".into()),
            ("SLURM_ARRAY_TASK_COUNT", "3".into()),
        ],
    )
    .output()
    .unwrap();
    assert!(!wrong.status.success());
    assert!(String::from_utf8_lossy(&wrong.stderr).contains("--array=0-2"));

    // The submission wires the merge to the array: an `sbatch` that records what it is given.
    let bin = dir.path().join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let log = dir.path().join("sbatch.log");
    std::fs::write(
        bin.join("sbatch"),
        format!("#!/usr/bin/env bash\necho \"$* SHARDS=$SHARDS EVAL_ARGS=$EVAL_ARGS\" >> {}\necho $((4000 + $(wc -l < {})))\n", log.display(), log.display()),
    )
    .unwrap();
    std::process::Command::new("chmod").args(["+x", bin.join("sbatch").to_str().unwrap()]).status().unwrap();
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap());
    let submitted = std::process::Command::new("bash")
        .args([
            "scripts/slurm/submit-eval.sh",
            "4",
            "runs/eval/x",
            "--policy",
            "runs/policy",
            "--cases",
            "10",
        ])
        .env("PATH", path)
        .output()
        .unwrap();
    assert!(submitted.status.success(), "{}", String::from_utf8_lossy(&submitted.stderr));
    let calls = std::fs::read_to_string(&log).unwrap();
    let calls: Vec<&str> = calls.lines().collect();
    assert!(calls[0].contains("--array=0-3") && calls[0].contains("eval-array.sbatch"), "{calls:?}");
    assert!(calls[0].contains("SHARDS=4 EVAL_ARGS=--policy runs/policy --cases 10"), "{calls:?}");
    assert!(
        calls[1].contains("--dependency=afterok:4001") && calls[1].contains("eval-merge.sbatch"),
        "{calls:?}"
    );
}

#[test]
fn simulator_mistakes_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x").display().to_string();
    let cases: [(&[&str], &str); 8] = [
        (&["eval", "sim", "--out", &out], "needs --policy"),
        (&["eval", "sim", "--baseline", "fixed-0-oracle", "--out", &out], "unknown baseline"),
        (
            &["eval", "sim", "--baseline", "expert", "--conditions", "foggy", "--out", &out],
            "unknown condition",
        ),
        (&["eval", "sim", "--baseline", "expert", "--shard", "2/2", "--out", &out], "--shard"),
        (&["collect", "--suite", "libero", "--episodes", "1", "--out", &out], "unknown suite"),
        (&["serve", "--policy", &out, "--port", "0"], "not a policy bundle"),
        (&["eval", "sim", "--policy", &out, "--out", &out], "not a policy bundle"),
        (&["export", "--checkpoint", &out, "--out", &out], "neither a checkpoint"),
    ];
    for (args, expected) in cases {
        let result = sparkvla(args);
        assert!(!result.status.success(), "{args:?} succeeded");
        let stderr = String::from_utf8_lossy(&result.stderr);
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
    }
}

#[test]
fn the_cli_renders_in_the_calling_thread_unless_the_environment_says_otherwise() {
    let bench = |threads: Option<&str>| {
        let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_sparkvla"));
        command.args(["bench", "rollout", "--episodes", "1"]);
        match threads {
            Some(value) => command.env("LP_NUM_THREADS", value),
            None => command.env_remove("LP_NUM_THREADS"),
        };
        let out = command.output().expect("the binary runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let printed = bench(None);
    assert!(printed.contains("LP_NUM_THREADS=0)"), "{printed}");
    let printed = bench(Some("2"));
    assert!(printed.contains("LP_NUM_THREADS=2)"), "{printed}");
}
