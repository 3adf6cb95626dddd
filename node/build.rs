//! The build script of every crate that links libtorch (`defnet`, and through
//! `build = "../../build.rs"` `defnet-model` and `defnet-node`): links their binaries and tests
//! against the project's libtorch so they run without LD_LIBRARY_PATH, and with the `cuda`
//! feature keeps `libtorch_cuda` linked.

fn main() {
    // Not `rerun-if-changed=build.rs`: for the crates that share this file from another
    // folder that path does not exist, and cargo would then rerun it (and rebuild the crate)
    // on every build. Changes to this file itself rebuild it anyway.
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    // Exported by torch-sys (`links = "tch"`) to crates that depend on it directly.
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=torch-sys did not report its libtorch lib dir; binaries need LD_LIBRARY_PATH");
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_some() {
        // The linker's --as-needed drops libtorch_cuda (nothing references its symbols
        // directly), and then CUDA is never registered with the dispatcher.
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-L{lib}");
        println!("cargo:rustc-link-arg=-ltorch");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
