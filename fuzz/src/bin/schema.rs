//! AFL++ harness of the `schema` target (`raed_tests::fuzz::schema`).
fn main() {
    afl::fuzz!(|data: &[u8]| raed_tests::fuzz::schema(data));
}
