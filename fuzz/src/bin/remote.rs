//! AFL++ harness of the `remote` target (`raed_tests::fuzz::remote`).
fn main() {
    afl::fuzz!(|data: &[u8]| raed_tests::fuzz::remote(data));
}
