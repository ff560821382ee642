//! Child process of the crash tests: creates an archive under the root given
//! as the first argument, prints its directory, then appends synthetic
//! episodes forever (or up to the second argument), printing `committed N`
//! after each append returns. The parent kills it with SIGKILL at a moment
//! of its choosing.

use raed_client::archive::{ArchiveWriter, ExperimentInfo, WriterOptions};
use raed_client::testing::{episode, small_schema};
use std::io::Write;

fn main() {
    let mut args = std::env::args().skip(1);
    let root = args.next().expect("usage: raed-test-writer ROOT [EPISODES] [SYNC]");
    let limit: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(u64::MAX);
    let sync = args.next().is_none_or(|a| a != "nosync");
    let schema = small_schema();
    let info = ExperimentInfo { name: "crash".into(), ..ExperimentInfo::default() };
    let mut w = ArchiveWriter::create(
        std::path::Path::new(&root),
        info,
        schema.clone(),
        WriterOptions::new(sync),
    )
    .expect("create archive");
    let out = std::io::stdout();
    let mut out = out.lock();
    writeln!(out, "dir {}", w.dir().display()).expect("stdout");
    out.flush().expect("stdout");
    let mut i = 0u64;
    while i < limit {
        let ep = episode(&schema, i, raed_tests::episode_len(i), raed_tests::episode_end(i));
        w.append_episode(&ep.as_steps(), 0).expect("append");
        i += 1;
        writeln!(out, "committed {i}").expect("stdout");
        out.flush().expect("stdout");
    }
}
