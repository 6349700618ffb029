//! Shared helpers of the integration tests: reading the parity fixtures, running the binary.
#![allow(dead_code)]

use makegnn::engine::{Geometry, ImageInput, MatchOptions, Model};
use safetensors::tensor::{Dtype, SafeTensors};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Spawn `cmd` (the binary's `serve`) on 127.0.0.1 port 0 and return it with the address it
/// bound, read from its "listening" log line on stderr. A thread keeps draining stderr, so the
/// server never blocks on a full pipe; past `limit` without that line the test fails.
pub fn spawn_on_port_0(cmd: &mut Command, limit: Duration) -> (Child, std::net::SocketAddr) {
    use std::io::{BufRead, BufReader};
    let mut child = cmd
        .env("MAKEGNN_ADDR", "127.0.0.1:0")
        .env("MAKEGNN_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if line.contains(" listening ") {
                let addr = line
                    .split_whitespace()
                    .find_map(|w| w.strip_prefix("addr="))
                    .and_then(|a| a.parse::<std::net::SocketAddr>().ok());
                let _ = tx.send(addr);
            }
        }
    });
    match rx.recv_timeout(limit) {
        Ok(Some(addr)) => (child, addr),
        other => {
            let _ = child.kill();
            panic!("no listening address within {limit:?}: {other:?}");
        }
    }
}

/// Send SIGTERM to `child` and wait for its exit; past `limit` it is killed and the test fails.
pub async fn sigterm_and_wait(child: &mut Child, limit: Duration) -> ExitStatus {
    let st = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("still running {limit:?} after SIGTERM");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

pub fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("fixtures")
}

pub fn load_model(name: &str) -> Model {
    Model::load(fixture_dir().join(format!("{name}.safetensors"))).expect("fixture model loads")
}

/// The tensors of one `<model>_cases.safetensors` file.
pub struct Cases {
    bytes: Vec<u8>,
    pub names: Vec<String>,
}

impl Cases {
    pub fn load(model: &str) -> Cases {
        let bytes = std::fs::read(fixture_dir().join(format!("{model}_cases.safetensors")))
            .expect("cases file");
        let (_, meta) = SafeTensors::read_metadata(&bytes).expect("metadata");
        let cases = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("cases").cloned())
            .expect("cases list");
        let names: Vec<String> = serde_json::from_str(&cases).expect("cases json");
        Cases { bytes, names }
    }

    /// A metadata entry of the file, parsed as a JSON list of names.
    pub fn list(&self, key: &str) -> Vec<String> {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).expect("metadata");
        let v = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(key).cloned())
            .unwrap_or_else(|| panic!("no metadata entry {key}"));
        serde_json::from_str(&v).expect("list json")
    }

    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("cases parse")
    }

    pub fn has(&self, name: &str) -> bool {
        self.st().names().contains(&name)
    }

    pub fn f32s(&self, name: &str) -> Vec<f32> {
        let st = self.st();
        let t = st.tensor(name).unwrap_or_else(|_| panic!("missing {name}"));
        assert_eq!(t.dtype(), Dtype::F32, "{name}");
        t.data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }

    pub fn f64s(&self, name: &str) -> Vec<f64> {
        let st = self.st();
        let t = st.tensor(name).unwrap_or_else(|_| panic!("missing {name}"));
        assert_eq!(t.dtype(), Dtype::F64, "{name}");
        t.data()
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }

    pub fn i64s(&self, name: &str) -> Vec<i64> {
        let st = self.st();
        let t = st.tensor(name).unwrap_or_else(|_| panic!("missing {name}"));
        assert_eq!(t.dtype(), Dtype::I64, "{name}");
        t.data()
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }

    /// The options a case was generated with.
    pub fn options(&self, case: &str) -> MatchOptions {
        let o = self.f64s(&format!("{case}.opt"));
        MatchOptions {
            threshold: o[0] as f32,
            sinkhorn_iters: o[1] as usize,
            ratio: o[2],
            k: if o[3] < 0.0 {
                None
            } else {
                Some(o[3] as usize)
            },
            prune_threshold: self.prune(case).unwrap_or(0.0),
            exit_confidence: self.exit_confidence(case).unwrap_or(0.0),
            ..MatchOptions::default()
        }
    }

    /// The pruning threshold of a pruning case.
    pub fn prune(&self, case: &str) -> Option<f32> {
        let key = format!("{case}.prune");
        self.has(&key).then(|| self.f64s(&key)[0] as f32)
    }

    /// The early-exit share of an early-exit case.
    pub fn exit_confidence(&self, case: &str) -> Option<f32> {
        let key = format!("{case}.exit_confidence");
        self.has(&key).then(|| self.f64s(&key)[0] as f32)
    }

    /// One image's inputs of a case.
    pub fn input(&self, case: &str, side: usize) -> CaseImage {
        let g = |k: &str| self.f32s(&format!("{case}.in.{k}{side}"));
        let size = g("size");
        let geometry = self
            .has(&format!("{case}.in.sizes{side}"))
            .then(|| (g("sizes"), g("oris")));
        CaseImage {
            keypoints: g("kpts"),
            descriptors: g("desc"),
            scores: g("scores"),
            geometry,
            width: size[0],
            height: size[1],
        }
    }
}

/// One image of a fixture case, owned.
pub struct CaseImage {
    pub keypoints: Vec<f32>,
    pub descriptors: Vec<f32>,
    pub scores: Vec<f32>,
    /// SIFT sizes and orientations, in the cases that carry them.
    pub geometry: Option<(Vec<f32>, Vec<f32>)>,
    pub width: f32,
    pub height: f32,
}

impl CaseImage {
    pub fn as_input(&self) -> ImageInput<'_> {
        ImageInput {
            keypoints: &self.keypoints,
            descriptors: &self.descriptors,
            scores: Some(&self.scores),
            geometry: self.geometry.as_ref().map(|(s, o)| Geometry {
                sizes: s,
                orientations: o,
            }),
            width: self.width,
            height: self.height,
        }
    }
}
