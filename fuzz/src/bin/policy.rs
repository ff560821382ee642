//! AFL++ harness of the `policy` target: the actors' portable policy
//! decoder (`rae-actor --policy FILE` and the params channel); a policy
//! that decodes encodes back to itself and runs forward.
fn main() {
    afl::fuzz!(|data: &[u8]| raed_policy::fuzz_decode(data));
}
