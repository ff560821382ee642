//! AFL++ harness of the `study` target: study files (`raed run`), parsed,
//! checked and planned (`raed_study::fuzz_parse`).
fn main() {
    afl::fuzz!(|data: &[u8]| raed_study::fuzz_parse(data));
}
