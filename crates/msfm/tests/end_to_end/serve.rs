//! A trained Push-T policy leaves the repository: its exported bundle plans with no data root,
//! `msfm serve` answers the same plans as the native evaluation over HTTP (one request at a
//! time, in batches, from concurrent clients), refuses bad requests by field, and the Python
//! gym-pusht client drives it through the protocol.

use std::io::BufRead;
use std::path::Path;
use std::process::{Command, Output};

use crate::common::{json, msfm, serve, stderr, workspace};
use msfm_eval::plan_seed;
use msfm_serve::{Reply, send};
use serde_json::{Value, json};

/// Runs the binary in `cwd`, where the default data root (`../shared/data`, else `data/`) does
/// not exist.
fn msfm_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_msfm"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("the msfm binary runs")
}

fn episodes(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_served_bundle_plans_what_the_native_evaluation_planned() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    crate::common::train(&run, "pusht_msfm.toml", &msfm_testkit::PUSHT_TINY);
    let run_s = run.display().to_string();
    let eval_args = ["eval", "pusht", "--run", &run_s, "--seeds", "0..3", "--max-steps", "12"];
    let out = msfm(&eval_args);
    assert!(out.status.success(), "{}", stderr(&out));
    // Named by its parameters: a part of the protocol never takes the full protocol's name.
    let native_file = run.join("eval/pusht-legacy-nominal-best-seeds0-3-steps12.jsonl");
    let native = episodes(&native_file);

    // The bundle and the checkpoint plan without the data: evaluation from a directory with
    // no data root gives the same episodes, action for action.
    let bundle = dir.path().join("bundle");
    let out = msfm(&[
        "export",
        "--run",
        &run_s,
        "--format",
        "bundle",
        "--out",
        &bundle.display().to_string(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let exported: Value = serde_json::from_slice(&out.stdout).unwrap();
    for file in [
        "manifest.json",
        "config.toml",
        "model.bpk",
        "normalization.json",
        "atlas.bin",
        "state.json",
    ] {
        assert!(bundle.join(file).exists(), "{file} missing from the bundle");
    }
    assert!(!bundle.join("optimizer.bpk").exists());
    let elsewhere = dir.path().join("elsewhere/deeper");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let protocol = dir.path().join("protocol.json");
    std::fs::copy(msfm_testkit::shared_data().join("pusht/eval_protocol.json"), &protocol).unwrap();
    std::fs::remove_file(&native_file).unwrap();
    let mut moved = eval_args.to_vec();
    let protocol_s = protocol.display().to_string();
    moved.extend(["--protocol", &protocol_s]);
    // The totals are still there: replacing them needs --force.
    let out = msfm_in(&elsewhere, &moved);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--force"), "{}", stderr(&out));
    moved.push("--force");
    let out = msfm_in(&elsewhere, &moved);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(episodes(&native_file), native);

    // A changed byte is caught by the manifest, naming the file.
    let tampered = dir.path().join("tampered");
    let out = msfm(&[
        "export",
        "--run",
        &run_s,
        "--format",
        "bundle",
        "--out",
        &tampered.display().to_string(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let mut bytes = std::fs::read(tampered.join("normalization.json")).unwrap();
    bytes.push(b' ');
    std::fs::write(tampered.join("normalization.json"), bytes).unwrap();
    let out = msfm_in(
        &elsewhere,
        &["serve", "--bundle", &tampered.display().to_string(), "--addr", "127.0.0.1:0"],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("normalization.json") && stderr(&out).contains("fingerprint"),
        "{}",
        stderr(&out)
    );

    let (mut server, addr, log) = serve(
        &elsewhere,
        &["--bundle", &bundle.display().to_string(), "--addr", "127.0.0.1:0", "--token", "s3cret"],
    );
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    let auth = [("Authorization", "Bearer s3cret")];
    let get = |path: &str| runtime.block_on(send(addr, "GET", path, &[], b"")).unwrap();
    let act = |body: &[u8]| runtime.block_on(send(addr, "POST", "/act", &auth, body)).unwrap();
    let act_json = |body: Value| act(&serde_json::to_vec(&body).unwrap());

    assert_eq!(get("/health").json()["status"], "ok");
    let info = get("/info").json();
    assert_eq!(
        (info["task"].as_str(), info["method"].as_str(), info["horizon"].as_u64()),
        (Some("pusht"), Some("msfm"), Some(8))
    );
    assert_eq!(info["observation"], json!([{"key": "state", "width": 5}]));
    assert_eq!(
        (
            info["actions"]["width"].as_u64(),
            info["actions"]["count"].as_u64(),
            info["actions"]["execute"].as_u64()
        ),
        (Some(2), Some(8), Some(1))
    );
    assert_eq!(info["fingerprint"], exported["fingerprint"]);
    assert_eq!((info["step"].as_u64(), info["epoch"].as_u64()), (Some(76), Some(1)));

    // One plan, and two in one request: the first actions the native evaluation executed.
    let state = |e: &Value| e["init_state"].clone();
    let one =
        act_json(json!({"observation": {"state": state(&native[0])}, "seed": plan_seed(0, 0)}));
    assert_eq!(one.status, 200, "{}", String::from_utf8_lossy(&one.body));
    let one = one.json();
    assert_eq!(one["actions"].as_array().unwrap().len(), 8);
    assert_eq!(one["actions"][0], native[0]["actions"][0]);
    assert_eq!(one["off_manifold"], native[0]["off_proxy_per_plan"][0]);
    assert!(one["planning_ms"].as_f64().unwrap() > 0.0);
    let both = act_json(
        json!({"observations": [{"state": state(&native[1])}, {"state": state(&native[2])}],
                               "seeds": [plan_seed(1, 0), plan_seed(2, 0)]}),
    )
    .json();
    for (k, episode) in native[1..].iter().enumerate() {
        assert_eq!(both["plans"][k]["actions"][0], episode["actions"][0], "episode {}", k + 1);
    }
    // Without a seed the draws are fresh; with one they repeat.
    let fresh: Vec<Value> = (0..2)
        .map(|_| {
            act_json(json!({"observation": {"state": state(&native[0])}})).json()["actions"].clone()
        })
        .collect();
    assert_ne!(fresh[0], fresh[1]);

    // Bad requests: a JSON error naming the field, and the server goes on serving.
    let refused = |reply: Reply| (reply.status, reply.json()["field"].as_str().map(str::to_string));
    let no_auth = runtime
        .block_on(send(
            addr,
            "POST",
            "/act",
            &[],
            br#"{"observation": {"state": [1, 2, 3, 4, 5]}}"#,
        ))
        .unwrap();
    assert_eq!(refused(no_auth), (401, Some("Authorization".into())));
    assert_eq!(refused(act(b"{\"observation\": ")), (400, Some(String::new())));
    assert_eq!(
        refused(act_json(json!({"observation": {}}))),
        (400, Some("observation.state".into()))
    );
    assert_eq!(
        refused(act_json(json!({"observation": {"state": [1, 2, 3]}}))),
        (400, Some("observation.state".into()))
    );
    assert_eq!(
        refused(act_json(json!({"observation": {"state": [1, 2, 3, 4, "NaN"]}}))),
        (400, Some("observation.state[4]".into()))
    );
    assert_eq!(refused(act(&vec![b' '; 2 << 20])).0, 413);
    let many: Vec<Value> = (0..257).map(|_| json!({"state": [1, 2, 3, 4, 5]})).collect();
    assert_eq!(
        refused(act_json(json!({"observations": many}))),
        (413, Some("observations".into()))
    );
    assert_eq!(get("/nowhere").status, 404);

    // Concurrent clients are planned together.
    let body = serde_json::to_vec(
        &json!({"observation": {"state": state(&native[0])}, "seed": plan_seed(0, 0)}),
    )
    .unwrap();
    let replies: Vec<Reply> = runtime.block_on(async {
        let tasks: Vec<_> = (0..24)
            .map(|_| {
                let body = body.clone();
                tokio::spawn(async move {
                    send(addr, "POST", "/act", &[("Authorization", "Bearer s3cret")], &body).await
                })
            })
            .collect();
        let mut replies = Vec::new();
        for task in tasks {
            replies.push(task.await.unwrap().unwrap());
        }
        replies
    });
    assert!(
        replies
            .iter()
            .all(|r| r.status == 200 && r.json()["actions"][0] == native[0]["actions"][0])
    );
    let largest = replies.iter().map(|r| r.json()["batch"].as_u64().unwrap()).max().unwrap();
    assert!(largest > 1, "24 concurrent requests were planned one at a time");

    // The Python gym-pusht client runs the same protocol through the server.
    let python = crate::common::client_python("pusht");
    let url = format!("http://{addr}");
    let client = Command::new(&python)
        .arg(workspace().join("clients/pusht_gym.py"))
        .args([
            "--url",
            &url,
            "--run",
            &run_s,
            "--seeds",
            "0..3",
            "--max-steps",
            "12",
            "--token",
            "s3cret",
            "--protocol",
            &protocol_s,
        ])
        .output()
        .expect("the client runs");
    assert!(client.status.success(), "{}", stderr(&client));
    let gym = episodes(&run.join("eval/gympusht-legacy-nominal-best-seeds0-3-steps12.jsonl"));
    let totals = json(&run.join("eval/gympusht-legacy-nominal-best-seeds0-3-steps12.json"));
    assert_eq!((totals["episodes"].as_u64(), totals["max_steps"].as_u64()), (Some(3), Some(12)));
    for (g, n) in gym.iter().zip(&native) {
        assert_eq!(g["seed"], n["seed"]);
        assert_eq!(g["init_state"], n["init_state"]);
        let (ga, na) = (g["actions"][0].as_array().unwrap(), n["actions"][0].as_array().unwrap());
        for (a, b) in ga.iter().zip(na) {
            assert!(
                (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-6,
                "seed {}: {ga:?} vs {na:?}",
                g["seed"]
            );
        }
    }
    let out = msfm(&["report", "--run", &run_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        run.join("figures/eval_gympusht-legacy-nominal-best-seeds0-3-steps12_success.png").exists()
    );

    // SIGTERM drains and stops; every request left one log line.
    Command::new("kill").args(["-TERM", &server.id().to_string()]).status().unwrap();
    let status = server.wait().unwrap();
    assert!(status.success(), "msfm serve exited with {status}");
    let lines: Vec<String> = log.lines().map(Result::unwrap).collect();
    assert!(
        lines.iter().any(|l| l.starts_with("POST /act 200") && l.contains("batch=")),
        "{lines:?}"
    );
    assert!(lines.iter().any(|l| l.starts_with("POST /act 401")), "{lines:?}");
    assert!(lines.last().unwrap().contains("stopped"), "{lines:?}");
}
