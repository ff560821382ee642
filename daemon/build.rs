//! The daemon's tests run MuJoCo actors (raed-actors), and MuJoCo is a
//! shared library outside the system's search path (the PyPI wheel's,
//! installed by scripts/setup.sh): they find it through an rpath.
fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg-tests=-Wl,-rpath,{dir}");
    }
}
