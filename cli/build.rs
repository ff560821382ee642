//! `raed` runs studies with MuJoCo actors in it (`raed actor`, raed-actors),
//! and MuJoCo is a shared library outside the system's search path (the
//! PyPI wheel's, installed by scripts/setup.sh): the binary and the tests
//! find it through an rpath.
fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
