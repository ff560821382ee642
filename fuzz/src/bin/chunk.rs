//! AFL++ harness of the `chunk` target (`raed_tests::fuzz::chunk`).
fn main() {
    afl::fuzz!(|data: &[u8]| raed_tests::fuzz::chunk(data));
}
