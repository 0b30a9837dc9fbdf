//! Builds src/shim.cpp against the libtorch that tch links (`LIBTORCH`, set
//! by .cargo/config.toml to the project's .deps/python/torch). The Gloo
//! process group needs Gloo's headers, which PyTorch's wheel leaves out:
//! Debian's `libgloo-dev` (scripts/setup.sh installs it) or `GLOO_INCLUDE`.
//! Without them the shim builds without Gloo and creating a process group
//! fails with an error that says so.

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=src/shim.cpp");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=GLOO_INCLUDE");
    let libtorch = match std::env::var_os("LIBTORCH") {
        Some(p) => PathBuf::from(p),
        None => panic!(
            "expo-dist: LIBTORCH is not set (the project's .cargo/config.toml sets it to \
             .deps/python/torch; run scripts/setup.sh)"
        ),
    };
    let include = libtorch.join("include");
    let gloo = std::env::var_os("GLOO_INCLUDE")
        .map(PathBuf::from)
        .or_else(|| Some(PathBuf::from("/usr/include")))
        .filter(|dir| dir.join("gloo/algorithm.h").is_file());
    let mut build = cc::Build::new();
    build
        .cpp(true)
        .file("src/shim.cpp")
        .std("c++17")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        // PyTorch's wheels are built with the C++11 string ABI since 2.7.
        .define("_GLIBCXX_USE_CXX11_ABI", "1")
        .flag_if_supported("-Wno-unused-parameter")
        .flag_if_supported("-Wno-deprecated-declarations")
        .warnings(false);
    match &gloo {
        Some(dir) => {
            println!(
                "cargo:rerun-if-changed={}",
                dir.join("gloo/algorithm.h").display()
            );
            build.include(dir).define("USE_C10D_GLOO", None);
        }
        None => println!(
            "cargo:warning=expo-dist: Gloo's headers not found (apt-get install libgloo-dev, \
             or set GLOO_INCLUDE): building without the Gloo process group"
        ),
    }
    build.compile("expo_dist_shim");
    println!(
        "cargo:rustc-link-search=native={}",
        libtorch.join("lib").display()
    );
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
}
