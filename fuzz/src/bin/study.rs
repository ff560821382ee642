//! AFL++ harness of the `study` target: study files (`raed run`), parsed,
//! checked and planned (`raed::study::fuzz_parse`).
fn main() {
    afl::fuzz!(|data: &[u8]| raed::study::fuzz_parse(data));
}
