//! `bex sweep`: a study taken to the same results however often it is interrupted, by the local
//! pool (Ctrl-C, then SIGKILL, then a rerun) and by a real one-node Slurm cluster (one array task
//! requeued with `scontrol requeue`, one told its wall time is near), and every bad input refused
//! before anything is written.
//!
//! The Slurm test starts its own private cluster (munged, slurmctld, slurmd on free ports, all
//! state in a temporary folder) and stops what it started. Without Slurm's binaries it fails,
//! unless `BEX_SKIP_SLURM=1` skips it loudly.
use std::fs;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const BEX: &str = env!("CARGO_BIN_EXE_bex");
/// Four tiny runs: plain SAC with an 8-unit network on InvertedPendulum, two seeds × two gammas.
// Long enough that a run is still training when the pool is interrupted: at 600 steps a run
// took under a second on an idle machine and the Ctrl-C test found every run finished or not
// yet started (2 failures in 3 tries).
const STEPS: u64 = 3000;

fn study_text(runs_dir: &Path) -> String {
    format!(
        "runs_dir = \"{}\"\nthreads = 1\n[base]\ntask = \"InvertedPendulum-v4\"\nsteps = {STEPS}\n\
         hidden = [8]\nbatch_size = 16\nlearning_starts = 100\neval_every = 100\neval_episodes = 1\n\
         checkpoint_every = 100\n[grid]\nalgo = [\"sac\"]\nseed = [0, 1]\ngamma = [0.99, 0.9]\n",
        runs_dir.display()
    )
}

const NAMES: [&str; 4] = [
    "InvertedPendulum-v4-sac-s0-gamma=0.99",
    "InvertedPendulum-v4-sac-s0-gamma=0.9",
    "InvertedPendulum-v4-sac-s1-gamma=0.99",
    "InvertedPendulum-v4-sac-s1-gamma=0.9",
];

fn scratch(name: &str) -> PathBuf {
    let dir =
        Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("sweep-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes a study for `runs` next to it and returns the study file.
fn write_study(dir: &Path, runs: &str) -> PathBuf {
    let path = dir.join(format!("{runs}.toml"));
    fs::write(&path, study_text(&dir.join(runs))).unwrap();
    path
}

fn bex(args: &[&str]) -> Output {
    Command::new(BEX).args(args).output().unwrap()
}

fn text(output: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    )
}

/// metrics.csv without its wall-clock column (steps_per_s), as rows of fields.
fn metrics(run: &Path) -> Vec<Vec<String>> {
    let text = fs::read_to_string(run.join("metrics.csv"))
        .unwrap_or_else(|e| panic!("{}: {e}", run.display()));
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let wall = header.iter().position(|h| *h == "steps_per_s").unwrap();
    text.lines()
        .map(|l| {
            l.split(',')
                .enumerate()
                .filter(|(i, _)| *i != wall)
                .map(|(_, f)| f.to_string())
                .collect()
        })
        .collect()
}

/// The four runs trained by one uninterrupted `bex sweep run`: what every interrupted way of
/// running the study must reproduce.
fn reference() -> &'static Path {
    static REFERENCE: OnceLock<PathBuf> = OnceLock::new();
    REFERENCE.get_or_init(|| {
        let dir = scratch("reference");
        let study = write_study(&dir, "runs");
        let out = bex(&["sweep", "run", study.to_str().unwrap(), "--jobs", "2"]);
        assert!(out.status.success(), "{}", text(&out));
        dir.join("runs")
    })
}

fn assert_matches_reference(runs: &Path) {
    for name in NAMES {
        let (run, expected) = (runs.join(name), reference().join(name));
        assert!(run.join("DONE").exists(), "{name} is not DONE");
        let (got, want) = (metrics(&run), metrics(&expected));
        assert_eq!(got.len(), (STEPS / 100) as usize + 1, "{name}: rows");
        assert_eq!(
            got, want,
            "{name}: metrics.csv differs from the uninterrupted run"
        );
    }
}

fn newest_checkpoint(run: &Path) -> u64 {
    fs::read_dir(run.join("checkpoints"))
        .into_iter()
        .flatten()
        .filter_map(|e| {
            let name = e.ok()?.file_name().to_string_lossy().into_owned();
            name.strip_prefix("step-")?
                .strip_suffix(".pt")?
                .parse()
                .ok()
        })
        .max()
        .unwrap_or(0)
}

fn locked(run: &Path) -> bool {
    let Ok(file) = fs::File::open(run.join("LOCK")) else {
        return false;
    };
    // SAFETY: flock on a descriptor owned by `file`, released when it closes.
    unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) != 0 }
}

fn wait_for(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Waits until a run that is not finished has a checkpoint beyond `since` (mid-run), returns it.
fn mid_run(runs: &Path, since: &[u64], pool: &mut Child) -> usize {
    let start = Instant::now();
    loop {
        for (i, name) in NAMES.iter().enumerate() {
            let run = runs.join(name);
            if !run.join("DONE").exists() && newest_checkpoint(&run) > since[i] {
                return i;
            }
        }
        assert!(
            pool.try_wait().unwrap().is_none(),
            "the pool finished before it could be interrupted"
        );
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no run made progress"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn signal_stops(runs: &Path) -> usize {
    NAMES
        .iter()
        .map(|n| {
            fs::read_to_string(runs.join(n).join("train.log"))
                .unwrap_or_default()
                .matches("stopped by a signal")
                .count()
        })
        .sum()
}

#[test]
fn pool_stopped_by_ctrl_c_then_killed_then_rerun_ends_with_the_uninterrupted_results() {
    let dir = scratch("pool");
    let study = write_study(&dir, "runs");
    let runs = dir.join("runs");
    let start = || {
        Command::new(BEX)
            .args(["sweep", "run", study.to_str().unwrap(), "--jobs", "2"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let progress = || NAMES.map(|n| newest_checkpoint(&runs.join(n)));

    // Ctrl-C: the children stop at a checkpoint and the pool says how to continue.
    let mut pool = start();
    mid_run(&runs, &[0; 4], &mut pool);
    // From the markers alone, while the pool trains.
    let status = bex(&["sweep", "status", study.to_str().unwrap()]);
    assert!(text(&status).contains(" running "), "{}", text(&status));
    // SAFETY: kill(2) on the pid of our own child.
    unsafe { libc::kill(pool.id() as i32, libc::SIGINT) };
    let out = pool.wait_with_output().unwrap();
    assert!(!out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("continues every run"), "{}", text(&out));
    assert!(NAMES.iter().any(|n| !runs.join(n).join("DONE").exists()));
    assert!(
        signal_stops(&runs) >= 1,
        "no run stopped at a checkpoint on Ctrl-C"
    );

    // SIGKILL: the pool cannot clean up; its children get SIGTERM from the kernel and stop.
    let before = progress();
    let mut pool = start();
    mid_run(&runs, &before, &mut pool);
    pool.kill().unwrap();
    pool.wait().unwrap();
    wait_for(
        "the killed pool's children to exit",
        Duration::from_secs(30),
        || NAMES.iter().all(|n| !locked(&runs.join(n))),
    );
    assert!(
        signal_stops(&runs) >= 2,
        "no run stopped at a checkpoint when the pool died"
    );

    let out = start().wait_with_output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    assert_matches_reference(&runs);
    let status = bex(&["sweep", "status", study.to_str().unwrap()]);
    assert!(
        text(&status).contains("4 runs: 4 done, 0 running, 0 waiting, 0 failed"),
        "{}",
        text(&status)
    );
    // The table keeps the swept gamma apart: one row per (algo, gamma), two seeds each.
    let table = bex(&["table", "--study", study.to_str().unwrap(), "--last", "2"]);
    assert!(table.status.success(), "{}", text(&table));
    for row in ["| sac gamma=0.99 |", "| sac gamma=0.9 |"] {
        assert!(text(&table).contains(row), "{}", text(&table));
    }
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn shipped_studies_expand_to_table_1() {
    let studies = Path::new(env!("CARGO_MANIFEST_DIR")).join("../studies");
    for (file, runs) in [("table1.toml", 90), ("table1-local.toml", 60)] {
        let out = bex(&["sweep", "plan", studies.join(file).to_str().unwrap()]);
        assert!(out.status.success(), "{file}: {}", text(&out));
        assert!(
            text(&out).contains(&format!("\n{runs} runs\n")),
            "{file}: {}",
            text(&out)
        );
    }
    let out = bex(&[
        "sweep",
        "plan",
        studies.join("table1.toml").to_str().unwrap(),
    ]);
    assert!(
        text(&out).contains("Walker2d-v4-sac-mve-qu-s2  steps=1200000"),
        "{}",
        text(&out)
    );
    assert!(
        text(&out).contains("Swimmer-v4-sac-be-s0  steps=2000000"),
        "{}",
        text(&out)
    );
}

#[test]
fn plan_lists_every_run_and_bad_studies_are_refused() {
    let dir = scratch("plan");
    let study = write_study(&dir, "runs");
    let out = bex(&["sweep", "plan", study.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out));
    for name in NAMES {
        assert!(text(&out).contains(name), "{}", text(&out));
    }
    assert!(text(&out).contains("\n4 runs\n"));
    assert!(!dir.join("runs").exists(), "plan wrote something");

    let refuse = |body: &str, expected: &str, commands: &[&str]| {
        let path = dir.join("bad.toml");
        fs::write(&path, body).unwrap();
        for &command in commands {
            let out = bex(&["sweep", command, path.to_str().unwrap()]);
            assert!(!out.status.success(), "{command} accepted {body}");
            assert!(text(&out).contains(expected), "{command}: {}", text(&out));
        }
    };
    let every = ["plan", "run", "status"];
    refuse(
        "[grid]\nseed = [0, 1]\nsede = [2]\n",
        "unknown config key `sede`",
        &every,
    );
    refuse("[grid]\nseed = []\n", "empty grid", &["plan"]);
    refuse("[base]\nseed = 3\n", "empty grid", &["plan"]);
    refuse("[grid]\nseed = [0, 1, 0]\n", "would collide", &["plan"]);
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_runs_folder_holding_other_configs_under_the_study_names_is_refused_untouched() {
    let dir = scratch("mismatch");
    let study = write_study(&dir, "runs");
    let script = dir.join("s.sbatch");
    // Writing the script (no --submit) prepares the run directories.
    let out = bex(&[
        "sweep",
        "slurm",
        study.to_str().unwrap(),
        "--out",
        script.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    let syntax = Command::new("bash")
        .arg("-n")
        .arg(&script)
        .output()
        .unwrap();
    assert!(syntax.status.success(), "{}", text(&syntax));
    let config = dir.join("runs").join(NAMES[0]).join("config.toml");
    let saved = fs::read(&config).unwrap();

    fs::write(
        &study,
        study_text(&dir.join("runs")).replace(
            &format!("steps = {STEPS}"),
            &format!("steps = {}", STEPS + 100),
        ),
    )
    .unwrap();
    for args in [
        vec!["sweep", "run", study.to_str().unwrap()],
        vec![
            "sweep",
            "slurm",
            study.to_str().unwrap(),
            "--out",
            script.to_str().unwrap(),
        ],
    ] {
        let out = bex(&args);
        assert!(!out.status.success(), "{args:?} accepted a changed study");
        assert!(
            text(&out).contains("differ from the study"),
            "{}",
            text(&out)
        );
        let change = format!("steps: {STEPS} -> {}", STEPS + 100);
        assert!(text(&out).contains(&change), "{}", text(&out));
    }
    assert_eq!(fs::read(&config).unwrap(), saved);
    assert!(!dir.join("runs").join(NAMES[0]).join("train.log").exists());
    fs::remove_dir_all(&dir).unwrap();
}

/// A study that sweeps the explorer: the int8 run explores with the controller in the loop (its
/// `explorer.toml` written by the sweep, its pushes on schedule), the float run does not, and a
/// study that then changes a started run's controller is refused.
#[test]
fn a_study_puts_the_controller_in_the_loop_of_its_explorer_runs() {
    let dir = scratch("explorer");
    let runs = dir.join("runs");
    let body = |explorer: &str| {
        format!(
            "runs_dir = \"{}\"\n[base]\ntask = \"InvertedPendulum-v4\"\nalgo = \"sac-be\"\nsteps = 400\n\
             hidden = [16, 16]\nmodel_hidden = [16, 16]\nmembers = 3\ncandidates = 8\nbatch_size = 32\n\
             model_batch_size = 32\neval_every = 200\neval_episodes = 1\ncheckpoint_every = 200\n\
             push_every = 150\n[grid]\nseed = [0]\nexplorer = [\"float\", {explorer}]\n",
            runs.display()
        )
    };
    let study = dir.join("explorer.toml");
    fs::write(&study, body("\"int8\"")).unwrap();
    let out = bex(&["sweep", "run", study.to_str().unwrap(), "--jobs", "2"]);
    assert!(out.status.success(), "{}", text(&out));
    let int8 = runs.join("InvertedPendulum-v4-sac-be-s0-explorer=int8");
    let float = runs.join("InvertedPendulum-v4-sac-be-s0-explorer=float");
    for run in [&int8, &float] {
        assert!(run.join("DONE").exists(), "{}", run.display());
    }
    assert!(!float.join("explorer.toml").exists());
    let spec = fs::read_to_string(int8.join("explorer.toml")).unwrap();
    assert!(
        spec.contains("explorer = \"int8\"") && spec.contains("push_every = 150"),
        "{spec}"
    );
    let pushes = bex::robot::read_pushes(&int8).unwrap();
    let steps: Vec<u64> = pushes.iter().map(|p| p.step).collect();
    assert_eq!(steps, [steps[0], steps[0] + 150], "{pushes:?}");

    // The int8 run has trained: a study that pushes it on another schedule is refused, naming
    // both, and nothing is touched (the float run ignores the controller's keys).
    fs::write(
        &study,
        body("\"int8\"").replace("push_every = 150", "push_every = 300"),
    )
    .unwrap();
    let out = bex(&["sweep", "run", study.to_str().unwrap()]);
    assert!(
        !out.status.success(),
        "a started run's explorer was changed"
    );
    let said = text(&out);
    assert!(
        said.contains("InvertedPendulum-v4-sac-be-s0-explorer=int8: saved -> study")
            && said.contains("push_every=150")
            && said.contains("push_every=300")
            && !said.contains("explorer=float:"),
        "{said}"
    );
    assert_eq!(
        fs::read_to_string(int8.join("explorer.toml")).unwrap(),
        spec
    );
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_failing_run_is_retried_once_then_marked_failed_with_its_log() {
    let dir = scratch("failing");
    let study = dir.join("one.toml");
    let text_one = study_text(&dir.join("runs"))
        .replace("seed = [0, 1]", "seed = [0]")
        .replace("gamma = [0.99, 0.9]", "gamma = [0.99]");
    fs::write(&study, text_one).unwrap();
    let script = dir.join("s.sbatch");
    let out = bex(&[
        "sweep",
        "slurm",
        study.to_str().unwrap(),
        "--out",
        script.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    // A checkpoint that is not one: every `bex train --resume` of this run fails.
    let run = dir.join("runs").join(NAMES[0]);
    fs::write(
        run.join("checkpoints/step-0000000100.pt"),
        b"not a checkpoint",
    )
    .unwrap();

    let out = bex(&["sweep", "run", study.to_str().unwrap()]);
    assert!(!out.status.success());
    let said = text(&out);
    assert!(said.contains("retrying once"), "{said}");
    assert!(said.contains("failed twice"), "{said}");
    assert!(
        said.contains("corrupt"),
        "the log's last lines are missing: {said}"
    );
    assert!(run.join("FAILED").exists());
    let log = fs::read_to_string(run.join("train.log")).unwrap();
    assert_eq!(
        log.matches("bex: checkpoint").count(),
        2,
        "two attempts: {log}"
    );
    let status = bex(&["sweep", "status", study.to_str().unwrap()]);
    assert!(
        text(&status).contains("1 runs: 0 done, 0 running, 0 waiting, 1 failed"),
        "{}",
        text(&status)
    );
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn submitting_without_sbatch_or_without_bex_on_path_is_refused_before_writing() {
    let dir = scratch("tools");
    let study = write_study(&dir, "runs");
    // A PATH with bex but no sbatch.
    let with_bex = dir.join("with-bex");
    fs::create_dir_all(&with_bex).unwrap();
    std::os::unix::fs::symlink(BEX, with_bex.join("bex")).unwrap();
    // A PATH with an sbatch that would leave a mark, but no bex.
    let with_sbatch = dir.join("with-sbatch");
    fs::create_dir_all(&with_sbatch).unwrap();
    let mark = dir.join("sbatch-was-called");
    let fake = with_sbatch.join("sbatch");
    fs::write(
        &fake,
        format!("#!/bin/sh\ntouch {}\necho 1\n", mark.display()),
    )
    .unwrap();
    fs::set_permissions(&fake, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();

    for (path, expected) in [
        (&with_bex, "`sbatch` not found"),
        (&with_sbatch, "`bex` is not on PATH"),
    ] {
        let out = Command::new(BEX)
            .args(["sweep", "slurm", study.to_str().unwrap(), "--submit"])
            .env("PATH", path)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{}", text(&out));
        assert!(text(&out).contains(expected), "{}", text(&out));
        assert!(
            !dir.join("runs").exists(),
            "runs were prepared before the check"
        );
    }
    assert!(!mark.exists(), "sbatch was called");
    fs::remove_dir_all(&dir).unwrap();
}

/// A private one-node Slurm: munged, slurmctld and slurmd with every file in `dir`, stopped
/// (jobs cancelled, daemons killed by their pid files) when dropped.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
}

impl Cluster {
    fn start(dir: &Path) -> Self {
        let munge = dir.join("munge");
        for sub in ["munge", "state", "spool", "log"] {
            fs::create_dir_all(dir.join(sub)).unwrap();
        }
        use std::os::unix::fs::PermissionsExt;
        fs::set_permissions(&munge, fs::Permissions::from_mode(0o700)).unwrap();
        let mut key = vec![0u8; 1024];
        use std::io::Read;
        fs::File::open("/dev/urandom")
            .unwrap()
            .read_exact(&mut key)
            .unwrap();
        fs::write(munge.join("munge.key"), &key).unwrap();
        fs::set_permissions(munge.join("munge.key"), fs::Permissions::from_mode(0o600)).unwrap();
        let socket = munge.join("socket");
        let cluster = Self {
            dir: dir.to_path_buf(),
            conf: dir.join("slurm.conf"),
        };
        cluster.daemon(
            Command::new("munged")
                .arg(format!("--socket={}", socket.display()))
                .arg(format!("--key-file={}", munge.join("munge.key").display()))
                .arg(format!("--log-file={}", munge.join("log").display()))
                .arg(format!("--pid-file={}", munge.join("pid").display()))
                .arg(format!("--seed-file={}", munge.join("seed").display()))
                .arg("--force"),
        );
        let port = || {
            std::net::TcpListener::bind("127.0.0.1:0")
                .unwrap()
                .local_addr()
                .unwrap()
                .port()
        };
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let d = dir.display();
        fs::write(
            &cluster.conf,
            format!(
                "ClusterName=bextest\nSlurmctldHost=localhost\nSlurmctldPort={}\nSlurmdPort={}\n\
                 SlurmUser=root\nAuthType=auth/munge\n\
                 AuthInfo=cred_expire=5,socket={}\nProctrackType=proctrack/linuxproc\n\
                 TaskPlugin=task/none\nJobAcctGatherType=jobacct_gather/none\n\
                 AccountingStorageType=accounting_storage/none\nSelectType=select/cons_tres\n\
                 SelectTypeParameters=CR_Core\nReturnToService=2\n\
                 SchedulerParameters=batch_sched_delay=0,sched_interval=2\nMailProg=/bin/true\n\
                 StateSaveLocation={d}/state\nSlurmdSpoolDir={d}/spool\n\
                 SlurmctldPidFile={d}/slurmctld.pid\nSlurmdPidFile={d}/slurmd.pid\n\
                 SlurmctldLogFile={d}/log/slurmctld.log\nSlurmdLogFile={d}/log/slurmd.log\n\
                 NodeName=localhost NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=1000 State=UNKNOWN\n\
                 PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP\n",
                port(),
                port(),
                socket.display()
            ),
        )
        .unwrap();
        let conf = cluster.conf.to_str().unwrap().to_string();
        cluster.daemon(Command::new("slurmctld").args(["-c", "-f", &conf]));
        cluster.daemon(Command::new("slurmd").args(["-N", "localhost", "-f", &conf]));
        wait_for("the node to be idle", Duration::from_secs(30), || {
            cluster.client("sinfo", &["-h", "-N", "-o", "%T"]).trim() == "idle"
        });
        cluster
    }

    fn daemon(&self, command: &mut Command) {
        let out = command.output().unwrap();
        assert!(out.status.success(), "{command:?}: {}", text(&out));
    }

    fn client(&self, program: &str, args: &[&str]) -> String {
        let out = Command::new(program)
            .args(args)
            .env("SLURM_CONF", &self.conf)
            .output()
            .unwrap();
        text(&out)
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        self.client("scancel", &["--user", "root"]);
        let start = Instant::now();
        while !self.client("squeue", &["-h"]).trim().is_empty()
            && start.elapsed() < Duration::from_secs(20)
        {
            std::thread::sleep(Duration::from_millis(200));
        }
        for pid in ["slurmd.pid", "slurmctld.pid", "munge/pid"] {
            if let Some(pid) = fs::read_to_string(self.dir.join(pid))
                .ok()
                .and_then(|p| p.trim().parse::<i32>().ok())
            {
                // SAFETY: kill(2) on the pid a daemon this test started wrote.
                unsafe { libc::kill(pid, libc::SIGTERM) };
                // Gone once signal 0 finds no such process (they save state on the way out).
                let start = Instant::now();
                // SAFETY: as above; signal 0 only checks that the process exists.
                while unsafe { libc::kill(pid, 0) } == 0
                    && start.elapsed() < Duration::from_secs(10)
                {
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        }
    }
}

fn slurm_present() -> bool {
    let missing: Vec<&str> = ["munged", "slurmctld", "slurmd", "sbatch", "scontrol"]
        .into_iter()
        .filter(|tool| {
            !Command::new("sh")
                .args(["-c", &format!("command -v {tool}")])
                .output()
                .is_ok_and(|o| o.status.success())
        })
        .collect();
    if missing.is_empty() {
        return true;
    }
    if std::env::var("BEX_SKIP_SLURM").as_deref() == Ok("1") {
        eprintln!(
            "\n*** SKIPPED the Slurm job-array test: {} not installed and BEX_SKIP_SLURM=1 ***\n",
            missing.join(", ")
        );
        return false;
    }
    panic!(
        "{} not found: scripts/setup.sh installs Debian's slurmctld slurmd slurm-client munge \
         (or set BEX_SKIP_SLURM=1 to skip this test)",
        missing.join(", ")
    );
}

#[test]
fn slurm_array_with_a_requeue_and_a_wall_time_signal_ends_with_the_local_results() {
    if !slurm_present() {
        return;
    }
    let reference = reference();
    let dir = scratch("slurm");
    // munged wants a short socket path in a folder only its user can write: keep it in /tmp.
    let cluster_dir = std::env::temp_dir().join(format!("bex-slurm-{}", std::process::id()));
    let _ = fs::remove_dir_all(&cluster_dir);
    let cluster = Cluster::start(&cluster_dir);
    let study = write_study(&dir, "runs");
    let runs = dir.join("runs");
    let bin = Path::new(BEX).parent().unwrap();
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = Command::new(BEX)
        .args([
            "sweep",
            "slurm",
            study.to_str().unwrap(),
            "--submit",
            "--max-running",
            "2",
        ])
        .args(["--cpus-per-task", "1", "--time", "00:30:00"])
        .env("PATH", &path)
        .env("SLURM_CONF", &cluster.conf)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let job = String::from_utf8_lossy(&out.stdout).trim().to_string();
    assert!(job.parse::<u64>().is_ok(), "no job id: {}", text(&out));

    // Mid-run, task 0 gets the wall-time warning (as --signal=B:USR1 sends it) and task 1 is
    // requeued by hand.
    let mut pending = vec![
        (0, vec!["scancel", "--batch", "--signal=USR1"]),
        (1, vec!["scontrol", "requeue"]),
    ];
    let mut interruptions = Vec::new();
    let start = Instant::now();
    while !pending.is_empty() {
        pending.retain(|(task, command)| {
            let run = runs.join(NAMES[*task]);
            assert!(
                !run.join("DONE").exists(),
                "{} finished before it was interrupted",
                NAMES[*task]
            );
            if newest_checkpoint(&run) == 0 {
                return true;
            }
            // Spawned, not waited for: the poll must not stall while slurmctld answers.
            let sent = Command::new(command[0])
                .args(&command[1..])
                .arg(format!("{job}_{task}"))
                .env("SLURM_CONF", &cluster.conf)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap();
            interruptions.push((command.join(" "), sent));
            false
        });
        assert!(
            start.elapsed() < Duration::from_secs(90),
            "the array did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let slurm_out = |task: usize| {
        fs::read_to_string(runs.join(format!(".slurm/runs-{job}_{task}.out"))).unwrap_or_default()
    };
    for (command, mut sent) in interruptions {
        if command.starts_with("scancel") {
            // scancel retries while its task requeues itself ("job can not be altered now") and
            // would signal the restarted task again: end it once the task has requeued.
            wait_for("task 0 to requeue itself", Duration::from_secs(60), || {
                slurm_out(0).contains("requeueing") || sent.try_wait().unwrap().is_some()
            });
            let _ = sent.kill();
            sent.wait().unwrap();
        } else {
            let out = sent.wait_with_output().unwrap();
            assert!(out.status.success(), "{command}: {}", text(&out));
        }
    }
    wait_for(
        "every run to be DONE and the array to end",
        Duration::from_secs(120),
        || {
            NAMES.iter().all(|n| runs.join(n).join("DONE").exists())
                && cluster.client("squeue", &["-h"]).trim().is_empty()
        },
    );
    for task in [0, 1] {
        let info = cluster.client("scontrol", &["show", "job", &format!("{job}_{task}")]);
        assert!(
            info.contains("Restarts=1"),
            "task {task} was not requeued:\n{info}"
        );
        assert!(info.contains("JobState=COMPLETED"), "task {task}:\n{info}");
        let expected = [
            "before the time limit; requeueing",
            "(Slurm ended the task)",
        ][task];
        assert!(
            slurm_out(task).contains(expected),
            "task {task}: no `{expected}`"
        );
        let log = fs::read_to_string(runs.join(NAMES[task]).join("train.log")).unwrap();
        assert!(
            log.contains("stopped by a signal"),
            "task {task} did not checkpoint:\n{log}"
        );
    }
    let status = bex(&["sweep", "status", study.to_str().unwrap()]);
    assert!(
        text(&status).contains("4 runs: 4 done"),
        "{}",
        text(&status)
    );
    assert_matches_reference(&runs);
    assert!(reference.exists());
    drop(cluster);
    fs::remove_dir_all(&cluster_dir).unwrap();
    fs::remove_dir_all(&dir).unwrap();
}
