//! Child processes of a test: started with [`Spawn`], killed when their [`Process`] is dropped.

use std::ffi::OsStr;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use gyro_proto::learner::v1::learner_client::LearnerClient;
use tonic::transport::Channel;

/// How long a server may take to print that it listens (a debug build on two busy cores).
const STARTUP: Duration = Duration::from_secs(60);

/// A command to start as a test's child process.
pub struct Spawn {
    command: Command,
}

impl Spawn {
    /// `program`, with `RUST_LOG=warn`, without `GYRO_TOKEN` and with no stdin.
    pub fn new(program: impl AsRef<OsStr>) -> Spawn {
        let mut command = Command::new(program);
        command
            .env("RUST_LOG", "warn")
            .env_remove("GYRO_TOKEN")
            .stdin(Stdio::null());
        Spawn { command }
    }

    pub fn arg(mut self, arg: impl AsRef<OsStr>) -> Spawn {
        self.command.arg(arg);
        self
    }

    pub fn args<I, S>(mut self, args: I) -> Spawn
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        self.command.args(args);
        self
    }

    pub fn env(mut self, key: &str, value: impl AsRef<OsStr>) -> Spawn {
        self.command.env(key, value);
        self
    }

    /// Starts it; its stdout lines and its stderr are read as they come.
    pub fn start(mut self) -> Process {
        let what = format!("{:?}", self.command);
        let mut child = self
            .command
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
        let stdout = child.stdout.take().expect("piped stdout");
        let mut stderr = child.stderr.take().expect("piped stderr");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = mpsc::channel();
        let kept = lines.clone();
        let out = std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                kept.lock().unwrap().push(line.clone());
                let _ = tx.send(line);
            }
        });
        let log = Arc::new(Mutex::new(String::new()));
        let kept = log.clone();
        let err = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n @ 1..) = stderr.read(&mut buf) {
                kept.lock()
                    .unwrap()
                    .push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        });
        Process {
            child,
            what,
            lines,
            next: rx,
            stderr: log,
            readers: vec![out, err],
        }
    }
}

/// A running child process, killed (SIGKILL) when dropped.
pub struct Process {
    child: Child,
    what: String,
    lines: Arc<Mutex<Vec<String>>>,
    next: mpsc::Receiver<String>,
    stderr: Arc<Mutex<String>>,
    /// The threads reading its stdout and stderr (they end when it exits).
    readers: Vec<JoinHandle<()>>,
}

impl Process {
    /// Waits for the next stdout line that starts with `prefix` and returns the rest of it,
    /// trimmed; panics (with the process's stderr) when it exits or takes over a minute.
    pub fn wait_for(&self, prefix: &str) -> String {
        let deadline = Instant::now() + STARTUP;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.next.recv_timeout(left) {
                Ok(line) => {
                    if let Some(rest) = line.strip_prefix(prefix) {
                        return rest.trim().to_string();
                    }
                }
                Err(_) => panic!(
                    "{} printed no line {prefix:?}\nstdout: {:?}\nstderr:\n{}",
                    self.what,
                    self.lines(),
                    self.stderr()
                ),
            }
        }
    }

    /// Every stdout line so far.
    pub fn lines(&self) -> Vec<String> {
        self.lines.lock().unwrap().clone()
    }

    /// Everything it wrote on stderr so far (all of it once [`Process::wait_exit`] or
    /// [`Process::kill`] returned).
    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// Its exit status, if it has exited.
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().expect("the child can be waited for")
    }

    /// Waits up to `limit` for it to exit; panics (with its stderr) if it does not.
    pub fn wait_exit(&mut self, limit: Duration) -> ExitStatus {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(status) = self.try_wait() {
                self.join_readers();
                return status;
            }
            assert!(
                Instant::now() < deadline,
                "{} did not exit within {limit:?}\nstderr:\n{}",
                self.what,
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// SIGKILL, and wait until it is gone.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        self.join_readers();
    }

    /// Waits until its output is read to the end (it has exited) — up to 2 s: a grandchild that
    /// inherited the pipes (chromedriver's Chromium) can keep them open after it is gone, and
    /// then its readers are left to end on their own instead of hanging the test.
    fn join_readers(&mut self) {
        let deadline = Instant::now() + Duration::from_secs(2);
        while self.readers.iter().any(|r| !r.is_finished()) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        for reader in self.readers.drain(..) {
            if reader.is_finished() {
                let _ = reader.join();
            }
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A `gyro-server sim` child.
pub struct Sim {
    pub process: Process,
    /// `http://127.0.0.1:PORT`, as it printed it.
    pub url: String,
}

impl Sim {
    pub fn kill(&mut self) {
        self.process.kill();
    }
}

/// Starts `gyro-server sim --listen 127.0.0.1:0 EXTRA…` (`bin`: the gyro-server binary) and
/// waits for `gyro-server sim listening on URL`.
pub fn sim(bin: impl AsRef<OsStr>, extra: &[&str]) -> Sim {
    let process = Spawn::new(bin)
        .args(["sim", "--listen", "127.0.0.1:0"])
        .args(extra)
        .start();
    let url = process.wait_for("gyro-server sim listening on ");
    Sim { process, url }
}

/// A `gyro-server learner` (or `up`) child.
pub struct Learner {
    pub process: Process,
    /// `http://127.0.0.1:PORT` of the gRPC service.
    pub grpc: String,
    /// `127.0.0.1:PORT` of the HTTP server.
    pub http: String,
}

impl Learner {
    /// Starts a learner or `up` (`spawn` holds the command and its arguments; give it loopback
    /// addresses with port 0) and waits until it printed its addresses and `/healthz` answers.
    pub fn start(spawn: Spawn) -> Learner {
        let process = spawn.start();
        let grpc = process.wait_for("learner grpc listening on ");
        let http = process.wait_for("learner http listening on http://");
        process.wait_for("dashboard: ");
        let learner = Learner {
            process,
            grpc,
            http,
        };
        learner.wait_healthy();
        learner
    }

    /// An HTTP client of its API.
    pub fn api(&self) -> crate::Http {
        crate::Http::new(&self.http)
    }

    /// A gRPC client of its learner service.
    pub async fn client(&self) -> LearnerClient<Channel> {
        LearnerClient::new(crate::grpc_channel(&self.grpc).await)
    }

    /// The port of its gRPC service.
    pub fn grpc_port(&self) -> u16 {
        self.grpc
            .rsplit(':')
            .next()
            .and_then(|p| p.parse().ok())
            .expect("a port")
    }

    fn wait_healthy(&self) {
        let deadline = Instant::now() + STARTUP;
        while !crate::http::healthz(&self.http) {
            assert!(
                Instant::now() < deadline,
                "{} never answered /healthz\nstderr:\n{}",
                self.process.what,
                self.process.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn kill(&mut self) {
        self.process.kill();
    }
}

/// Starts `gyro-server learner` on loopback ports (any free ones) with `--data data` and
/// `extra` arguments; see [`Learner::start`].
pub fn learner(bin: impl AsRef<OsStr>, data: &Path, extra: &[&str]) -> Learner {
    learner_with(Spawn::new(bin), data, extra)
}

/// [`learner`] from a prepared `spawn` of the gyro-server binary (e.g. with more environment
/// variables).
pub fn learner_with(spawn: Spawn, data: &Path, extra: &[&str]) -> Learner {
    Learner::start(
        spawn
            .args([
                "learner",
                "--listen",
                "127.0.0.1:0",
                "--http",
                "127.0.0.1:0",
            ])
            .args([OsStr::new("--data"), data.as_os_str()])
            .args(extra),
    )
}

/// The binary `bin` of workspace package `package`, in the profile (debug or release) and
/// target directory of the running test, built with cargo once per test process.
pub fn workspace_binary(package: &str, bin: &str) -> PathBuf {
    static BUILT: OnceLock<Mutex<Vec<(String, PathBuf)>>> = OnceLock::new();
    let built = BUILT.get_or_init(|| Mutex::new(Vec::new()));
    let mut built = built.lock().unwrap();
    if let Some((_, path)) = built.iter().find(|(b, _)| b == bin) {
        return path.clone();
    }
    // A test executable is PROFILE_DIR/deps/NAME-HASH; binaries are PROFILE_DIR/NAME.
    let exe = std::env::current_exe().expect("the test's own path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("the test runs from a cargo target directory")
        .to_path_buf();
    let workspace = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let mut build = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    build
        .current_dir(workspace)
        .args(["build", "-q", "-p", package, "--bin", bin]);
    if profile_dir.file_name().is_some_and(|n| n == "release") {
        build.arg("--release");
    }
    if let Some(target) = profile_dir.parent() {
        build.env("CARGO_TARGET_DIR", target);
    }
    let status = build.status().expect("cargo runs");
    assert!(status.success(), "building {package}'s {bin} failed");
    let path = profile_dir.join(bin);
    built.push((bin.to_string(), path.clone()));
    path
}
