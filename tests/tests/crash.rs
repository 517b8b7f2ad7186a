//! Crash test of delivery with real processes: the `edge` binary streams to a real `host`
//! binary over TCP and is `kill -9`ed at random instants (150–900 ms after each start) again
//! and again, the host too (24 times in 60 rounds), each restarted on its own files (buffer
//! directory, SQLite `--db`). Some rounds tear the buffer's last write (the newest segment
//! file is cut short inside its last record) and one round runs the box with a file-size
//! limit (`RLIMIT_FSIZE`, `SIGXFSZ` ignored, so writes fail with `EFBIG`: the stand-in for a
//! full disk, since a real full file system needs root here). At the end the box drains to the
//! host and every report the box made must be in the host's journal exactly once, with the
//! same bytes.
//!
//! Which reports were made: the box's `--made-log` (one file per run, so a size limit or a
//! kill never mixes runs), written after each report's append to the store returned, outside
//! the store: `seq capture_time_us crc32` (CRC-32/ISO-HDLC of the report's postcard bytes).
//! A kill can lose at most the line of the last report of a run; such a report, if delivered,
//! shows up in the host as "unlogged" (at most one per kill). A torn write destroys the last
//! record of the newest segment: the test finds it by its payload (the suffix of the file
//! whose CRC-32 is a made-log line's) and lists that (seq, crc) as destroyed; a destroyed
//! report may be missing from the host (it is not, if it was delivered before the kill).
//! Everything else logged must be in the host with the same CRC (a different CRC means the
//! host holds another report under that seq), and no seq may appear twice in the made logs
//! (a seq reused after a crash: a host that had the first report would drop the second).
//!
//! `cargo test -p e2e --test crash` runs 60 edge kills and 24 host kills (every 5th round while
//! the box streams, and before every tear round so the torn record is still unacked) in about
//! 40 s; `CRASH_SEED` replays a run, `CRASH_ROUNDS` sets the number of rounds, `CRASH_KEEP=1`
//! keeps the files (logs, buffer, journal) of a passing run, and
//! `cargo test -p e2e --test crash -- --ignored` runs the 500-kill sweep. The binaries come
//! from the same target directory (`cargo build -p edge -p host`; `cargo test --workspace`
//! builds them). Storage-full uses `/usr/bin/prlimit` and `sh` (util-linux, POSIX), and SIGINT
//! is sent with `/usr/bin/kill`, so the test needs no extra `nix` features.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use protocol::{DeviceId, FrameReport};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const SITE_ID: &str = "crash-test";
const DEVICE: DeviceId = 9;
const CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
/// Every how many rounds the host is killed too.
const HOST_KILL_EVERY: usize = 5;
/// Every how many rounds the buffer's last write is torn.
const TEAR_EVERY: usize = 4;
/// The round that runs with a file-size limit (storage full).
const STORAGE_FULL_ROUND: usize = 7;
/// File-size limit of that round, bytes: about ten records of the store (and the run's made
/// log, which starts empty, fills after them).
const STORAGE_FULL_BYTES: u64 = 512;
/// How long the box runs in that round, milliseconds (past the limit).
const STORAGE_FULL_MS: u64 = 2500;
/// How long the final drain may take.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(20);

#[test]
fn edge_and_host_killed_again_and_again_lose_nothing() {
    let rounds = std::env::var("CRASH_ROUNDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    crash_run(rounds);
}

/// The long sweep (bench-like, about 5 minutes): 500 edge kills, 200 host kills, 125 tears.
#[test]
#[ignore = "long sweep: cargo test -p e2e --test crash -- --ignored"]
fn crash_sweep_500_kills() {
    crash_run(500);
}

/// Paths of the two binaries, next to this test executable's `deps` directory.
fn binaries() -> (PathBuf, PathBuf) {
    let exe = std::env::current_exe().expect("the test executable's path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_path_buf();
    let edge = dir.join("edge");
    let host = dir.join("host");
    assert!(
        edge.is_file() && host.is_file(),
        "the crash test runs the edge and host binaries from {}: build them first with \
         `cargo build -p edge -p host` (cargo test --workspace builds them)",
        dir.display()
    );
    (edge, host)
}

fn site_toml(port: u16, ir_dir: &Path, looping: bool) -> String {
    format!(
        r#"[site]
id = "{SITE_ID}"
origin_lat_deg = 47.0
origin_lon_deg = 8.0

[keys]
host_key_file = "keys/host.key"
registry_file = "keys/registry.toml"

[[devices]]
id = {DEVICE}
name = "box-crash"
link = {{ tcp = "127.0.0.1:{port}" }}

[devices.rgb]
width = 640
height = 480
fx = 500.0
fy = 500.0
cx = 319.5
cy = 239.5
k1 = 0.0
k2 = 0.0
p1 = 0.0
p2 = 0.0
k3 = 0.0
position_m = [0.0, 0.0, 5.0]

[devices.ir]
width = 240
height = 320
fx = 300.0
fy = 300.0
cx = 119.5
cy = 159.5
k1 = 0.0
k2 = 0.0
p1 = 0.0
p2 = 0.0
k3 = 0.0
position_m = [0.0, 0.0, 5.0]

[devices.edge]
health_period_ms = 200
stall_timeout_ms = 1000

[devices.edge.rgb]
kind = "none"

[devices.edge.ir]
kind = "images"
path = "{ir}"
fps = 15.0
loop = {looping}
"#,
        ir = ir_dir.display(),
    )
}

/// A free TCP port on loopback (bound and released; the host binds it again at each start).
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

fn log_file(path: &Path) -> File {
    OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .unwrap()
}

struct Files {
    dir: PathBuf,
    edge_bin: PathBuf,
    host_bin: PathBuf,
    site: PathBuf,
    drain_site: PathBuf,
    /// The box's key file, made by `host keys enrol`.
    key: PathBuf,
    db: PathBuf,
    buffer: PathBuf,
    port: u16,
}

impl Files {
    fn made_log(&self, run: usize) -> PathBuf {
        self.dir.join(format!("made-{run:05}.log"))
    }

    fn start_host(&self) -> Child {
        let child = Command::new(&self.host_bin)
            .args(["run", "--config"])
            .arg(&self.site)
            .arg("--db")
            .arg(&self.db)
            .args(["--listen", &format!("127.0.0.1:{}", self.port)])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(log_file(&self.dir.join("host.stdout")))
            .stderr(log_file(&self.dir.join("host.stderr")))
            .spawn()
            .expect("starting host run");
        let started = Instant::now();
        while TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(
                started.elapsed() < Duration::from_secs(15),
                "the host did not listen on {} within 15 s; see {}",
                self.port,
                self.dir.join("host.stderr").display()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        child
    }

    /// Starts `edge run` for run number `run`; `fsize_limit` runs it under `RLIMIT_FSIZE`
    /// with `SIGXFSZ` ignored (writes past the limit fail with `EFBIG`).
    fn start_edge(&self, run: usize, site: &Path, fsize_limit: Option<u64>) -> Child {
        let mut cmd = match fsize_limit {
            None => Command::new(&self.edge_bin),
            Some(bytes) => {
                let mut c = Command::new("sh");
                // An ignored signal stays ignored across exec.
                c.args(["-c", "trap '' XFSZ; exec \"$@\"", "sh", "/usr/bin/prlimit"])
                    .arg(format!("--fsize={bytes}:{bytes}"))
                    .arg("--")
                    .arg(&self.edge_bin);
                c
            }
        };
        cmd.args(["run", "--config"])
            .arg(site)
            .arg("--key")
            .arg(&self.key)
            .args(["--device", &DEVICE.to_string(), "--buffer-dir"])
            .arg(&self.buffer)
            .args(["--host", &format!("127.0.0.1:{}", self.port)])
            .arg("--made-log")
            .arg(self.made_log(run))
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(log_file(&self.dir.join("edge.stdout")));
        if fsize_limit.is_some() {
            // A pipe: the log files are past the size limit already (and a few seconds of
            // warnings fit its buffer).
            cmd.stderr(Stdio::piped());
        } else {
            cmd.stderr(log_file(&self.dir.join("edge.stderr")));
        }
        cmd.spawn().expect("starting edge run")
    }
}

/// One line of a made log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Made {
    seq: u64,
    crc: u32,
}

/// The whole lines of one made log (a torn last line, impossible with one write per line,
/// would be ignored: that report counts as not made).
fn read_made_log(path: &Path) -> Vec<Made> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Vec::new(),
        Err(e) => panic!("reading {}: {e}", path.display()),
    };
    let mut out = Vec::new();
    for line in text.split_inclusive('\n') {
        let Some(line) = line.strip_suffix('\n') else {
            break;
        };
        let mut parts = line.split_whitespace();
        let (Some(seq), Some(_time), Some(crc), None) =
            (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            panic!("bad made-log line {line:?} in {}", path.display());
        };
        out.push(Made {
            seq: seq.parse().expect("made-log seq"),
            crc: u32::from_str_radix(crc, 16).expect("made-log crc"),
        });
    }
    out
}

fn read_all_made(files: &Files, runs: usize) -> Vec<Made> {
    (0..runs)
        .flat_map(|r| read_made_log(&files.made_log(r)))
        .collect()
}

/// The newest segment file of the buffer (by modification time, then name), so the test
/// keeps working if the store renames its files.
fn newest_segment(buffer: &Path) -> Option<PathBuf> {
    let mut best: Option<(std::time::SystemTime, PathBuf)> = None;
    for entry in std::fs::read_dir(buffer).ok()? {
        let entry = entry.ok()?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if !(name.starts_with("seg-") && name.ends_with(".log")) {
            continue;
        }
        let mtime = entry.metadata().ok()?.modified().ok()?;
        let key = (mtime, entry.path());
        if best.as_ref().is_none_or(|b| key > *b) {
            best = Some(key);
        }
    }
    best.map(|(_, p)| p)
}

/// Tears the last record of the newest segment if it is the report of a made-log line:
/// finds the payload as the file's suffix whose CRC-32 is that line's, sizes the record's
/// header by its format (`SVR1` magic with a 20-byte header, or a bare `[len][crc]` 8-byte
/// one), and cuts 1..=record length bytes. Returns the destroyed report.
fn tear_last_record(buffer: &Path, last_made: &[Made], rng: &mut StdRng) -> Option<Made> {
    let path = newest_segment(buffer)?;
    let bytes = std::fs::read(&path).ok()?;
    let window = bytes.len().min(4096);
    for start in (bytes.len() - window..bytes.len()).rev() {
        let crc = CRC32.checksum(&bytes[start..]);
        let Some(made) = last_made.iter().rev().find(|m| m.crc == crc) else {
            continue;
        };
        // The suffix must decode as that report (a CRC collision on a shorter suffix would
        // be absurdly unlikely, but cheap to rule out).
        match postcard::from_bytes::<FrameReport>(&bytes[start..]) {
            Ok(r) if r.seq == made.seq => {}
            _ => continue,
        }
        let payload = (bytes.len() - start) as u64;
        let header = if start >= 20 && &bytes[start - 20..start - 16] == b"SVR1" {
            20
        } else if start >= 8
            && u32::from_le_bytes(bytes[start - 8..start - 4].try_into().unwrap()) as u64 == payload
        {
            8
        } else {
            0
        };
        let cut = rng.random_range(1..=payload + header);
        let file = OpenOptions::new().write(true).open(&path).unwrap();
        file.set_len(bytes.len() as u64 - cut).unwrap();
        file.sync_all().unwrap();
        return Some(*made);
    }
    None
}

fn kill9(child: &mut Child) -> Option<ExitStatus> {
    // Still running? (An exit before the kill is a crash of its own.)
    let early = child.try_wait().unwrap();
    if early.is_none() {
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
    }
    early
}

fn sigint_and_wait(child: &mut Child, what: &str) -> ExitStatus {
    let status = Command::new("/usr/bin/kill")
        .args(["-s", "INT", &child.id().to_string()])
        .status()
        .expect("running /usr/bin/kill");
    assert!(status.success(), "kill -INT {what} failed");
    let started = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if started.elapsed() > Duration::from_secs(10) {
            child.kill().unwrap();
            panic!("{what} did not stop within 10 s of SIGINT");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The host's journal: seq → CRC-32 of every stored report's postcard bytes, and how many
/// rows each seq has.
fn journal(db: &Path) -> (BTreeMap<u64, u32>, usize) {
    let rows = host::journal::read_reports(db, SITE_ID).expect("reading the host journal");
    let mut by_seq = BTreeMap::new();
    let mut duplicates = 0;
    for (device, report) in rows {
        assert_eq!(device, DEVICE, "a report of an unknown device");
        let body = postcard::to_stdvec(&report).unwrap();
        if by_seq.insert(report.seq, CRC32.checksum(&body)).is_some() {
            duplicates += 1;
        }
    }
    (by_seq, duplicates)
}

fn crash_run(rounds: usize) {
    let t0 = Instant::now();
    let seed = std::env::var("CRASH_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(1, |d| d.as_nanos() as u64)
        });
    println!("crash test: seed {seed} (CRASH_SEED={seed} replays the instants), {rounds} rounds");
    let mut rng = StdRng::seed_from_u64(seed);
    let (edge_bin, host_bin) = binaries();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = std::env::temp_dir().join(format!("e2e-crash-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let port = free_port();
    // The radiometric mug frame of testdata/thermal alone: the one that matches the IR
    // calibration below (the others are other sizes and would not make reports).
    let ir_dir = dir.join("ir");
    std::fs::create_dir_all(&ir_dir).unwrap();
    std::os::unix::fs::symlink(
        root.join("testdata/thermal/thermal_flirone_mug.jpg"),
        ir_dir.join("mug.jpg"),
    )
    .unwrap();
    let site = dir.join("site.toml");
    std::fs::write(&site, site_toml(port, &ir_dir, true)).unwrap();
    // The drain run's camera ends after the last image, so the box stops making reports.
    let drain_site = dir.join("drain.toml");
    std::fs::write(&drain_site, site_toml(port, &ir_dir, false)).unwrap();
    // Keys as an operator makes them: the host key and registry, then the box enrolled.
    let box_dir = dir.join("box");
    let init: Vec<&std::ffi::OsStr> = ["keys", "init", "--config"]
        .iter()
        .map(std::ffi::OsStr::new)
        .chain([site.as_os_str()])
        .collect();
    let enrol: Vec<&std::ffi::OsStr> = ["keys", "enrol", "--device", "9", "--out"]
        .iter()
        .map(std::ffi::OsStr::new)
        .chain([box_dir.as_os_str(), "--config".as_ref(), site.as_os_str()])
        .collect();
    for args in [init, enrol] {
        let out = Command::new(&host_bin).args(&args).output().unwrap();
        assert!(
            out.status.success(),
            "host {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let files = Files {
        key: box_dir.join(format!("box-{DEVICE}.key")),
        buffer: dir.join("buffer"),
        db: dir.join("host.db"),
        dir: dir.clone(),
        edge_bin,
        host_bin,
        site,
        drain_site,
        port,
    };
    println!("crash test: files in {}", dir.display());

    let mut host = files.start_host();
    let (mut edge_kills, mut host_kills, mut early_exits) = (0usize, 0usize, 0usize);
    let mut destroyed: Vec<Made> = Vec::new();
    let mut tear_misses = 0usize;
    let mut storage_full_made = None;
    for round in 0..rounds {
        let limit = (round == STORAGE_FULL_ROUND).then_some(STORAGE_FULL_BYTES);
        // A tear round runs with the host down (kill -9ed first), so the box's last records
        // are still unacked (an acked segment is deleted and there would be nothing to tear).
        let tear =
            round % TEAR_EVERY == TEAR_EVERY - 2 || (round + 10 >= rounds && destroyed.len() < 5);
        if tear {
            if let Some(status) = kill9(&mut host) {
                panic!("round {round}: the host exited by itself ({status})");
            }
            host_kills += 1;
        }
        let mut edge = files.start_edge(round, &files.site, limit);
        let alive_ms = if limit.is_some() {
            STORAGE_FULL_MS
        } else {
            rng.random_range(150..=900)
        };
        if round % HOST_KILL_EVERY == HOST_KILL_EVERY - 1 && !tear {
            // The host dies while the box streams to it, and comes back on the same --db.
            let host_dies_ms = rng.random_range(0..=alive_ms);
            std::thread::sleep(Duration::from_millis(host_dies_ms));
            if let Some(status) = kill9(&mut host) {
                panic!("round {round}: the host exited by itself ({status})");
            }
            host_kills += 1;
            host = files.start_host();
            std::thread::sleep(Duration::from_millis(alive_ms - host_dies_ms));
        } else {
            std::thread::sleep(Duration::from_millis(alive_ms));
        }
        if let Some(status) = kill9(&mut edge) {
            early_exits += 1;
            println!("round {round}: edge exited by itself ({status}) before its kill");
        }
        edge_kills += 1;
        if limit.is_some() {
            let made = read_made_log(&files.made_log(round)).len();
            let mut stderr = String::new();
            if let Some(mut pipe) = edge.stderr.take() {
                std::io::Read::read_to_string(&mut pipe, &mut stderr).unwrap();
            }
            let lines: Vec<&str> = stderr.lines().collect();
            let errors: Vec<&&str> = lines
                .iter()
                .filter(|l| l.contains("ERROR") || l.contains("WARN"))
                .collect();
            println!(
                "round {round}: storage full (RLIMIT_FSIZE {STORAGE_FULL_BYTES} B, EFBIG): \
                 {made} reports made in {alive_ms} ms, {} warnings/errors logged, first: {}",
                errors.len(),
                errors.first().map_or("-", |l| l.as_ref())
            );
            storage_full_made = Some(made);
        }
        if tear {
            let recent = read_made_log(&files.made_log(round));
            match tear_last_record(&files.buffer, &recent, &mut rng) {
                Some(m) => destroyed.push(m),
                None => tear_misses += 1,
            }
            host = files.start_host();
        }
    }

    // Drain: the box runs once more with a camera that ends, so it stops making reports and
    // sends everything it holds; wait until the journal holds every made report.
    let drain_run = rounds;
    let mut edge = files.start_edge(drain_run, &files.drain_site, None);
    let destroyed_set: BTreeSet<Made> = destroyed.iter().copied().collect();
    let drain_started = Instant::now();
    loop {
        let made = read_all_made(&files, drain_run + 1);
        let (held, _) = journal(&files.db);
        let missing = made
            .iter()
            .filter(|m| !destroyed_set.contains(m) && !held.contains_key(&m.seq))
            .count();
        if missing == 0 && drain_started.elapsed() > Duration::from_secs(2) {
            break;
        }
        if drain_started.elapsed() > DRAIN_TIMEOUT {
            println!("drain: {missing} made reports still missing after {DRAIN_TIMEOUT:?}");
            break;
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    let edge_status = sigint_and_wait(&mut edge, "edge run");
    let host_status = sigint_and_wait(&mut host, "host run");

    // The verdict.
    let made = read_all_made(&files, drain_run + 1);
    let (held, duplicates) = journal(&files.db);
    let mut expected: BTreeMap<u64, Vec<u32>> = BTreeMap::new();
    for m in made.iter().filter(|m| !destroyed_set.contains(m)) {
        expected.entry(m.seq).or_default().push(m.crc);
    }
    // A seq made twice, even if the first report was destroyed by a tear before the host got
    // it: the store must never reuse a seq (a host that had the first would drop the second).
    let mut made_count: BTreeMap<u64, usize> = BTreeMap::new();
    for m in &made {
        *made_count.entry(m.seq).or_default() += 1;
    }
    let reused: Vec<u64> = made_count
        .iter()
        .filter(|(_, n)| **n > 1)
        .map(|(s, _)| *s)
        .collect();
    let logged: BTreeSet<u64> = made.iter().map(|m| m.seq).collect();
    let mut missing = Vec::new();
    let mut mismatches = Vec::new();
    for (seq, crcs) in &expected {
        match held.get(seq) {
            None => missing.push(*seq),
            Some(crc) if crcs.iter().any(|c| c != crc) => mismatches.push(*seq),
            Some(_) => {}
        }
    }
    let destroyed_lost = destroyed
        .iter()
        .filter(|m| held.get(&m.seq) != Some(&m.crc))
        .count();
    // Seqs of the storage-full run: from its first made seq to the next run's first. A report
    // the store could not write is held in memory and sent, but not logged as made.
    let storage_full_seqs = {
        let first = |run: usize| read_made_log(&files.made_log(run)).first().map(|m| m.seq);
        let start = first(STORAGE_FULL_ROUND).unwrap_or(u64::MAX);
        let end = (STORAGE_FULL_ROUND + 1..=drain_run)
            .find_map(first)
            .unwrap_or(u64::MAX);
        start..end
    };
    let (unlogged_full, unlogged): (Vec<u64>, Vec<u64>) = held
        .keys()
        .filter(|s| !logged.contains(s))
        .partition(|s| storage_full_seqs.contains(s));
    let (unlogged_full, unlogged) = (unlogged_full.len(), unlogged.len());
    println!(
        "crash test: edge kills {edge_kills}, host kills {host_kills}, torn writes {} \
         ({tear_misses} tear attempts found no made record at the end of the newest segment), \
         storage-full round made {}, early exits {early_exits}",
        destroyed.len(),
        storage_full_made.map_or("-".into(), |n| n.to_string()),
    );
    println!(
        "crash test: reports made {} (logged), in host {}, destroyed by torn writes {} ({} of \
         them lost, the rest delivered before the tear), unlogged in host {unlogged} (+ {unlogged_full} held in memory only in the \
         storage-full run), \
         duplicates {duplicates}, mismatches {}, seqs reused {}, missing {}, total {:.1} s",
        made.len(),
        held.len(),
        destroyed.len(),
        destroyed_lost,
        mismatches.len(),
        reused.len(),
        missing.len(),
        t0.elapsed().as_secs_f64()
    );
    println!("crash test: destroyed {destroyed:?}");
    let stdout_tail = |name: &str| {
        let text = std::fs::read_to_string(dir.join(name)).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(15)..].join("\n")
    };
    let context = format!(
        "seed {seed}; files in {}\nedge stderr tail:\n{}\nhost stderr tail:\n{}",
        dir.display(),
        stdout_tail("edge.stderr"),
        stdout_tail("host.stderr")
    );
    assert!(
        edge_status.success(),
        "edge run after SIGINT: {edge_status}; {context}"
    );
    assert!(
        host_status.success(),
        "host run after SIGINT: {host_status}; {context}"
    );
    assert_eq!(
        early_exits, 0,
        "the box exited before being killed; {context}"
    );
    assert!(edge_kills >= 50.min(rounds), "{context}");
    assert!(host_kills >= 10.min(rounds / HOST_KILL_EVERY), "{context}");
    assert!(
        destroyed.len() >= 5.min(rounds / TEAR_EVERY),
        "too few torn writes landed on a made record; {context}"
    );
    assert!(
        made.len() >= rounds,
        "the box made too few reports to test anything; {context}"
    );
    assert_eq!(duplicates, 0, "a seq twice in the journal; {context}");
    assert!(
        reused.is_empty(),
        "seqs made twice with different reports (a seq reused after a crash): {reused:?}; {context}"
    );
    assert!(
        mismatches.is_empty(),
        "the host holds a different report under these seqs: {mismatches:?}; {context}"
    );
    assert!(
        missing.is_empty(),
        "{} made reports are not in the host: {missing:?}; {context}",
        missing.len()
    );
    assert!(
        unlogged <= edge_kills,
        "more unlogged reports in the host ({unlogged}) than kills ({edge_kills}); {context}"
    );
    if std::env::var_os("CRASH_KEEP").is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    let _ = std::io::stdout().flush();
}
