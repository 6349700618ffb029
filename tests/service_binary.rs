//! The `makegnn` binary: `serve` answers, drains and exits 0 on SIGTERM; bad weights refuse to
//! start with a clear message; `info` prints the config.
#![cfg(feature = "server")]

mod common;

use common::{fixture_dir, sigterm_and_wait, spawn_on_port_0};
use makegnn::client::{proto, Client};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};

const BIN: &str = env!("CARGO_BIN_EXE_makegnn");

#[test]
fn info_prints_config() {
    let out = Command::new(BIN)
        .args(["info"])
        .arg(fixture_dir().join("tiny_makegnn.safetensors"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(s.contains("descriptor_dim:   32"), "{s}");
    assert!(s.contains("name:             tiny_makegnn"), "{s}");
    assert!(s.contains("threshold:        0.2 "), "{s}");
}

#[test]
fn bad_weights_refuse_to_start() {
    let dir = std::env::temp_dir().join(format!("makegnn-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let truncated = dir.join("truncated.safetensors");
    let bytes = std::fs::read(fixture_dir().join("tiny_makegnn.safetensors")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    // One bit flipped in the last tensor's data: the sha256 in the metadata no longer matches.
    let flipped = dir.join("flipped.safetensors");
    let mut f = bytes.clone();
    let last = f.len() - 1;
    f[last] ^= 0x10;
    std::fs::write(&flipped, &f).unwrap();
    for w in [dir.join("missing.safetensors"), truncated, flipped] {
        let (status, err) = serve_must_exit(&w, &[]);
        assert!(!status.success(), "{w:?} started");
        assert!(err.contains("cannot load weights"), "{err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Run `makegnn serve --weights WEIGHTS` with these extra flags; it must exit (not serve)
/// within 30 s. Returns the exit status and stderr.
fn serve_must_exit(
    weights: &std::path::Path,
    flags: &[&std::ffi::OsStr],
) -> (std::process::ExitStatus, String) {
    let mut child = Command::new(BIN)
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--metrics-addr",
            "off",
            "--weights",
        ])
        .arg(weights)
        .args(flags)
        .env_remove("MAKEGNN_TLS_CERT")
        .env_remove("MAKEGNN_TLS_KEY")
        .env_remove("MAKEGNN_TLS_CLIENT_CA")
        .env_remove("MAKEGNN_AUTH_TOKEN_FILE")
        .env_remove("MAKEGNN_AUTH_TOKEN")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{flags:?}: still running after 30 s (it should have refused to start)");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut err);
    }
    (status, err)
}

#[test]
fn bad_security_flags_refuse_to_start() {
    let dir = std::env::temp_dir().join(format!("makegnn-badtls-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let junk = dir.join("junk.pem");
    std::fs::write(&junk, "not a certificate").unwrap();
    let key = rcgen::KeyPair::generate().unwrap();
    let cert = rcgen::CertificateParams::new(vec!["localhost".to_string()])
        .unwrap()
        .self_signed(&key)
        .unwrap();
    let (cert_pem, key_pem) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert_pem, cert.pem()).unwrap();
    std::fs::write(&key_pem, key.serialize_pem()).unwrap();
    let empty_token = dir.join("token");
    std::fs::write(&empty_token, "\n").unwrap();
    let missing = dir.join("missing.pem");
    let os = |s: &'static str| std::ffi::OsStr::new(s);
    let weights = fixture_dir().join("tiny_makegnn.safetensors");
    let cases: Vec<(Vec<&std::ffi::OsStr>, &str)> = vec![
        (
            vec![
                os("--tls-cert"),
                missing.as_os_str(),
                os("--tls-key"),
                key_pem.as_os_str(),
            ],
            "error: cannot read --tls-cert",
        ),
        (
            vec![
                os("--tls-cert"),
                junk.as_os_str(),
                os("--tls-key"),
                key_pem.as_os_str(),
            ],
            "error: TLS:",
        ),
        (
            vec![
                os("--tls-cert"),
                cert_pem.as_os_str(),
                os("--tls-key"),
                junk.as_os_str(),
            ],
            "error: TLS:",
        ),
        (vec![os("--tls-cert"), cert_pem.as_os_str()], "--tls-key"),
        (
            vec![os("--auth-token-file"), empty_token.as_os_str()],
            "error: --auth-token-file",
        ),
    ];
    for (flags, want) in cases {
        let (status, err) = serve_must_exit(&weights, &flags);
        assert!(!status.success(), "{flags:?} exited 0: {err}");
        assert!(err.contains(want), "{flags:?}: {err}");
    }
    // The valid pair is accepted (the refusals above are about the bad files, not the flags):
    // with a bad client CA it still refuses, after reading both.
    let (status, err) = serve_must_exit(
        &weights,
        &[
            os("--tls-cert"),
            cert_pem.as_os_str(),
            os("--tls-key"),
            key_pem.as_os_str(),
            os("--tls-client-ca"),
            junk.as_os_str(),
        ],
    );
    assert!(!status.success() && err.contains("error: TLS:"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test]
async fn serve_answers_then_drains_on_sigterm() {
    let mut cmd = Command::new(BIN);
    cmd.args([
        "serve",
        "--metrics-addr",
        "off",
        "--workers",
        "1",
        "--weights",
    ])
    .arg(fixture_dir().join("tiny_makegnn.safetensors"));
    let (mut child, addr) = spawn_on_port_0(&mut cmd, Duration::from_secs(30));
    let uri = format!("http://{addr}");
    let t0 = Instant::now();
    loop {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "server never SERVING"
        );
        if let Ok(ch) = tonic::transport::Endpoint::from_shared(uri.clone())
            .unwrap()
            .connect()
            .await
        {
            let mut h = HealthClient::new(ch);
            if let Ok(r) = h
                .check(HealthCheckRequest {
                    service: String::new(),
                })
                .await
            {
                if r.into_inner().status() == ServingStatus::Serving {
                    break;
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut c = Client::connect(uri).await.unwrap();
    let info = c.model_info().await.unwrap();
    assert_eq!(info.descriptor_dim, 32);
    let r = c
        .match_pair(proto::MatchRequest {
            id: "bin".into(),
            image0: Some(makegnn::client::image_f32(
                &[1.0, 2.0],
                &[0.1; 32],
                None,
                10.0,
                10.0,
            )),
            image1: Some(makegnn::client::image_f32(
                &[3.0, 4.0],
                &[0.1; 32],
                None,
                10.0,
                10.0,
            )),
            options: None,
        })
        .await
        .unwrap();
    assert_eq!(r.id, "bin");
    assert_eq!(r.matches0.len(), 1);
    let status = sigterm_and_wait(&mut child, Duration::from_secs(30)).await;
    assert_eq!(status.code(), Some(0));
}
