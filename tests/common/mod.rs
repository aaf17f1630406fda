//! Helpers the integration tests share: where the built executables are, a scratch directory
//! per test, the processes of a run, seeded numbers. Each test crate uses part of it.
#![allow(dead_code)]

use std::path::PathBuf;

pub const REPO: &str = env!("CARGO_MANIFEST_DIR");

/// A built executable of the workspace (`sgloc`, a stage, `examples/NAME`), beside `sgloc`.
pub fn exe(name: &str) -> PathBuf {
    let path = PathBuf::from(env!("CARGO_BIN_EXE_sgloc")).with_file_name(name);
    assert!(
        path.is_file(),
        "{} is not built: run `cargo build --release --workspace --bins --examples`",
        path.display()
    );
    path
}

/// `sgloc ARGS --out DIR/runs --json DIR/report.json` run from the repository, as a user
/// runs a tool: its stdout and its JSON report (a failure shows both output streams).
pub fn sgloc_report<S: AsRef<std::ffi::OsStr>>(
    args: &[S],
    dir: &std::path::Path,
) -> (String, serde_json::Value) {
    let json = dir.join("report.json");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sgloc"))
        .current_dir(REPO)
        .args(args)
        .arg("--out")
        .arg(dir.join("runs"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    (stdout, report)
}

/// The repository's pipeline file `base` (`pipeline.toml`, ...) played on the scenario file
/// `scenario`, its recordings in `DIR/recordings`, with `overlay` on top (TOML as an overlay
/// writes it: `remove = [...]` first, then the tables and keys that replace the base's). Both
/// are overlays, as a user would write them (`DIR/session.toml` on the base, `DIR/pipeline.toml`
/// on that); the base's relative paths stay the repository's. Returns `DIR/pipeline.toml`.
pub fn repo_pipeline(
    dir: &std::path::Path,
    base: &str,
    scenario: &std::path::Path,
    overlay: &str,
) -> PathBuf {
    let base_path = std::path::Path::new(REPO).join(base);
    let base_table: toml::Table =
        toml::from_str(&std::fs::read_to_string(&base_path).unwrap()).unwrap();
    // The base's own session is what its capture plays (`sim:SCENARIO`); every entry that
    // names it names `scenario` instead.
    let played = ["stages", "capture", "params"]
        .iter()
        .try_fold(&base_table, |t, key| t.get(*key)?.as_table())
        .and_then(|params| params.get("source")?.as_str()?.strip_prefix("sim:"))
        .unwrap_or_else(|| {
            panic!(
                "{}: the capture plays no simulated session",
                base_path.display()
            )
        })
        .to_string();
    fn renamed(from: &toml::Table, played: &str, scenario: &str, into: &mut toml::Table) {
        for (key, value) in from {
            match value {
                toml::Value::String(s) if s == played => {
                    into.insert(key.clone(), scenario.into());
                }
                toml::Value::String(s) if s.strip_prefix("sim:") == Some(played) => {
                    into.insert(key.clone(), format!("sim:{scenario}").into());
                }
                toml::Value::Table(inner) => {
                    let mut sub = toml::Table::new();
                    renamed(inner, played, scenario, &mut sub);
                    if !sub.is_empty() {
                        into.insert(key.clone(), toml::Value::Table(sub));
                    }
                }
                _ => {}
            }
        }
    }
    let mut session = toml::Table::new();
    renamed(
        &base_table,
        &played,
        scenario.to_str().unwrap(),
        &mut session,
    );
    let mut run = toml::Table::new();
    run.insert(
        "recordings_dir".into(),
        dir.join("recordings").display().to_string().into(),
    );
    session.insert("run".into(), toml::Value::Table(run));
    session.insert("base".into(), base_path.display().to_string().into());
    let session_path = dir.join("session.toml");
    std::fs::write(&session_path, toml::to_string(&session).unwrap()).unwrap();
    let path = dir.join("pipeline.toml");
    std::fs::write(
        &path,
        format!("base = \"{}\"\n{overlay}\n", session_path.display()),
    )
    .unwrap();
    path
}

/// An empty directory for test `name` of `suite`, this process's own.
pub fn scratch(suite: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sgloc-{suite}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The first process whose command line (its arguments, in order) `matches`, from `/proc`.
pub fn find_pid(matches: impl Fn(&[String]) -> bool) -> Option<i32> {
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if matches(&args) {
            return Some(pid);
        }
    }
    None
}

/// Whether `args` hold `flag` followed by `value`.
pub fn has_arg(args: &[String], flag: &str, value: &str) -> bool {
    args.windows(2).any(|w| w[0] == flag && w[1] == value)
}

/// The process of `stage` in run `run_id` (of one attempt, if given).
pub fn stage_pid(run_id: &str, stage: &str, attempt: Option<u32>) -> Option<i32> {
    let attempt = attempt.map(|a| a.to_string());
    find_pid(|args| {
        has_arg(args, "--run-id", run_id)
            && has_arg(args, "--stage", stage)
            && attempt
                .as_deref()
                .is_none_or(|a| has_arg(args, "--attempt", a))
    })
}

/// Reads `child`'s stderr as it comes, on a thread (a child that logs much must never block on
/// a full pipe); join the handle for the text once the child ended.
pub fn drain_stderr(child: &mut std::process::Child) -> std::thread::JoinHandle<String> {
    let mut pipe = child.stderr.take().expect("stderr piped");
    std::thread::spawn(move || {
        let mut text = String::new();
        std::io::Read::read_to_string(&mut pipe, &mut text).ok();
        text
    })
}

/// A number from the environment, or `default`.
pub fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// xorshift64*: small, seeded (a failure repeats), good enough to pick mutations.
pub struct Rng(pub u64);

impl Rng {
    /// Seeded from `seed` and `name` (each test its own stream).
    pub fn for_test(seed: u64, name: &str) -> Self {
        Rng(seed
            ^ name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
                (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
            }))
    }
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    /// In `0..n` (0 if `n` is 0).
    pub fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
    /// An index in `0..n`.
    pub fn index(&mut self, n: usize) -> usize {
        self.below(n as u64) as usize
    }
    /// True `percent` times in 100.
    pub fn chance(&mut self, percent: u64) -> bool {
        self.below(100) < percent
    }
}

/// `n` processes spinning in the normal class beside a test, as other robot processes on the
/// plant computer's cores; killed when dropped.
pub struct Busy(Vec<std::process::Child>);

impl Busy {
    /// As many as the environment variable `name` says (none when unset).
    pub fn from_env(name: &str) -> Self {
        let n = std::env::var(name)
            .ok()
            .and_then(|n| n.parse().ok())
            .unwrap_or(0);
        Busy(
            (0..n)
                .map(|_| {
                    std::process::Command::new("sh")
                        .args(["-c", "while :; do :; done"])
                        .spawn()
                        .unwrap()
                })
                .collect(),
        )
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        for child in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}
