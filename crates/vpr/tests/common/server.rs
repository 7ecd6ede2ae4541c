//! A small real index and a running `vpr serve` process, shared by the serve tests.
//!
//! The index: the 17 San Francisco street images of sf-toy plus the Tokyo 24/7 Street View image
//! of tokyo-pair (18 real images), described with a VLAD model (64 words, unreduced) trained on sf-toy with the real
//! EfficientNet-Lite0 weights. The Tokyo query photo of tokyo-pair is the known match of that
//! Tokyo image. None of the shared images comes with a position, except that the Tokyo query
//! photo carries its phone's GPS in EXIF: 35°39'33.46"N 139°41'54.17"E. Tokyo 24/7 counts a
//! database image as the query's place when it lies within 25 m, so the Tokyo database image is
//! given that position (to within those 25 m); the sf-toy images have none.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// Plain VLAD, unreduced: a PCA-whitening fitted on 17 images maps every image outside its
/// training set to nearly the same direction (scores ~1.0 for unrelated pairs), which would make
/// a top-match check meaningless.
pub const PIPELINE: &str = "effnet-lite0/s16/top1000/pca40 | vlad(k=64) | none";
/// The Tokyo query's EXIF GPS (degrees, minutes, seconds above), in decimal degrees.
pub const TOKYO_LAT: f64 = 35.0 + 39.0 / 60.0 + 33.46 / 3600.0;
pub const TOKYO_LON: f64 = 139.0 + 41.0 / 60.0 + 54.17 / 3600.0;
/// The id `vpr index build` gives the Tokyo database image (its path below its --images folder).
pub const TOKYO_DB_ID: &str = "tokyo_db.png";

use super::{shared, vpr};

fn run(cmd: &mut Command) {
    let o = cmd.output().expect("run vpr");
    assert!(
        o.status.success(),
        "{:?} failed:\n{}{}",
        cmd,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Builds the test index once per test binary (in the target's temp dir) and returns its path.
pub fn index() -> &'static Path {
    static INDEX: OnceLock<PathBuf> = OnceLock::new();
    INDEX.get_or_init(|| {
        // One folder per test binary (they may run at the same time), rebuilt on every run.
        let exe = std::env::current_exe().unwrap();
        let stem = exe.file_stem().unwrap().to_string_lossy().into_owned();
        let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("index-{stem}"));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let model = root.join("sf.vprm");
        let t = Instant::now();
        run(vpr().args(["train", "--images"]).arg(shared("sf-toy/database")).args(["--pipeline", PIPELINE, "--out"]).arg(&model));
        let csv = root.join("positions.csv");
        std::fs::write(&csv, format!("path,lat,lon\n{TOKYO_DB_ID},{TOKYO_LAT},{TOKYO_LON}\n")).unwrap();
        let index = root.join("index");
        run(vpr()
            .args(["index", "build", "--model"])
            .arg(&model)
            .arg("--images")
            .arg(shared("sf-toy/database"))
            .arg(shared("tokyo-pair/database"))
            .arg("--positions")
            .arg(&csv)
            .arg("--out")
            .arg(&index));
        eprintln!("test index built in {:.1} s: {}", t.elapsed().as_secs_f64(), index.display());
        index
    })
}

/// A running `vpr serve` on a free loopback port; killed when dropped.
pub struct Server {
    child: Child,
    pub addr: SocketAddr,
    pub log: Arc<Mutex<String>>,
}

impl Server {
    /// Starts `vpr serve --index INDEX --addr 127.0.0.1:0 EXTRA...` and waits for its
    /// "listening on" line.
    pub fn start(extra: &[&str]) -> Server {
        Server::start_with(index(), extra)
    }

    /// Starts `vpr serve` on another index.
    pub fn start_with(index: &Path, extra: &[&str]) -> Server {
        let mut child = vpr()
            .arg("serve")
            .arg("--index")
            .arg(index)
            .args(["--addr", "127.0.0.1:0"])
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start vpr serve");
        let stderr = child.stderr.take().unwrap();
        let log = Arc::new(Mutex::new(String::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let log2 = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(rest) = line.split("listening on http://").nth(1) {
                    let addr = rest.split_whitespace().next().unwrap_or("").to_string();
                    let _ = tx.send(addr);
                }
                let mut l = log2.lock().unwrap();
                l.push_str(&line);
                l.push('\n');
            }
        });
        let addr = match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(a) => a.parse().expect("an address"),
            Err(_) => {
                let _ = child.kill();
                panic!("vpr serve did not start:\n{}", log.lock().unwrap());
            }
        };
        Server { child, addr, log }
    }

    /// True while the process runs (the server must survive every bad request).
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Sends SIGTERM (what `kill`, systemd and Kubernetes send to stop a service).
    pub fn terminate(&self) {
        self.signal("TERM");
    }

    /// Sends a signal by name (`TERM`, `HUP`).
    pub fn signal(&self, name: &str) {
        let ok = Command::new("kill").arg(format!("-{name}")).arg(self.child.id().to_string()).status().expect("run kill").success();
        assert!(ok, "kill -{name} failed");
    }

    /// Waits up to `timeout` for the process to exit; its status, or None if it still runs.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let t = Instant::now();
        while t.elapsed() < timeout {
            if let Ok(Some(st)) = self.child.try_wait() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The Tokyo query photo, scaled down to `max_side` and re-encoded as JPEG (the service scales
/// every photo to 640 px anyway; a smaller upload keeps the load test about the locator).
pub fn tokyo_query_jpeg(max_side: u32) -> Vec<u8> {
    let img = image::open(shared("tokyo-pair/query/tokyo_query.jpg")).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    let s = max_side as f64 / w.max(h) as f64;
    let small = image::imageops::resize(&img, (w as f64 * s) as u32, (h as f64 * s) as u32, image::imageops::FilterType::Triangle);
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&small).unwrap();
    out
}
