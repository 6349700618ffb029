//! Compiles proto/makegnn/v1/matcher.proto with the vendored protoc (no system protoc needed),
//! for the `server` feature; the engine alone needs nothing built.

#[cfg(not(feature = "server"))]
fn main() {}

#[cfg(feature = "server")]
fn main() -> Result<(), Box<dyn std::error::Error>> {
    use std::path::PathBuf;
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // Build scripts run single-threaded, so setting the variable here is sound.
    std::env::set_var("PROTOC", protoc);
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    println!("cargo:rerun-if-changed=proto");
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("makegnn_v1_descriptor.bin"))
        .compile_protos(&["proto/makegnn/v1/matcher.proto"], &["proto"])?;
    Ok(())
}
