//! Links the binary against the libtorch that torch-sys found (the project venv's PyTorch
//! wheel) with an rpath, so it runs without LD_LIBRARY_PATH. torch-sys sets no rpath itself.
//!
//! It also links libtorch_cuda with `--no-as-needed` when the wheel ships it: the linker's
//! default `--as-needed` drops it (no symbol of ours references it directly), and then
//! `tch::Cuda::is_available()` is false even on a GPU machine.
use std::path::Path;

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=torch-sys reported no libtorch directory; no rpath set");
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib_dir}");
    println!("cargo:rustc-link-search=native={lib_dir}");
    let lib = Path::new(&lib_dir);
    let cuda_libs = ["torch_cuda"]
        .into_iter()
        .filter(|name| lib.join(format!("lib{name}.so")).exists());
    for name in cuda_libs {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-l{name},--as-needed");
    }
}
