//! AFL++ harness of the `archive` target (`raed_tests::fuzz::archive`).
fn main() {
    afl::fuzz!(|data: &[u8]| raed_tests::fuzz::archive(data));
}
