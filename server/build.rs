//! Makes ciqld and the server's tests run without LD_LIBRARY_PATH: an rpath to the libtorch
//! and MuJoCo folders that `make deps` installed (absolute, for the checkout), and to
//! `$ORIGIN/../lib` (for an installed layout such as the Docker image's /opt/ciql).
use std::path::PathBuf;

fn main() {
    // ONNX's own message definitions, pinned (ONNX 1.17.0's onnx.proto, Apache-2.0, vendored
    // with its licence), compiled by protox (no system protoc) into prost types: the writer
    // of `ciqld export` builds graphs with them.
    let onnx = "../proto/third_party/onnx";
    println!("cargo:rerun-if-changed={onnx}/onnx.proto");
    let fds = protox::compile(["onnx.proto"], [onnx]).expect("compiling onnx.proto");
    prost_build::Config::new().compile_fds(fds).expect("generating ONNX's prost types");

    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let libtorch = std::env::var("LIBTORCH").map(PathBuf::from);
    let mujoco = std::env::var("MUJOCO_DYNAMIC_LINK_DIR").map(PathBuf::from);
    for dir in
        [libtorch.as_ref().map(|p| p.join("lib")), mujoco.as_ref().cloned()].into_iter().flatten()
    {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
    println!("cargo:rustc-link-arg=-Wl,-rpath,$ORIGIN/../lib");

    if let Ok(libtorch) = &libtorch {
        // A CUDA libtorch: nothing in our code references torch_cuda's symbols, so the linker
        // would drop it under --as-needed and tch::Cuda::is_available() would be false.
        if libtorch.join("lib/libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
        }
        let version_file = libtorch.join("build-version");
        println!("cargo:rerun-if-changed={}", version_file.display());
        let version = std::fs::read_to_string(&version_file).unwrap_or_else(|_| "unknown".into());
        println!("cargo:rustc-env=CIQL_LIBTORCH_VERSION={}", version.trim());
    }
}
