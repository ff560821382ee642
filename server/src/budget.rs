//! The kernel's per-process limits the daemon lives within: memory
//! mappings (`vm.max_map_count`) and file descriptors (`RLIMIT_NOFILE`).
//! Every archive file the daemon maps and every iceoryx2 port it opens
//! takes some of each; past the limit a mapping fails inside iceoryx2,
//! which has been seen to crash (SIGSEGV) rather than fail. So the daemon
//! counts what it holds before each experiment and stream it creates and
//! refuses the new work, naming the limit, while some headroom is left.

use std::path::Path;

/// What one new experiment or stream may take at most, kept free: the
/// iceoryx2 service and ports (a few dozen mappings and descriptors, seen
/// here), with room to spare.
pub const RESERVE_MAPS: usize = 512;
pub const RESERVE_FDS: usize = 64;

#[derive(Clone, Debug)]
pub struct Budget {
    /// Mappings the daemon may hold: the kernel's `vm.max_map_count`, or
    /// less where `--max-mappings` says so.
    pub max_maps: usize,
    /// Descriptors: the soft `RLIMIT_NOFILE`, raised at start to the hard.
    pub max_fds: usize,
}

impl Budget {
    /// Raises the soft descriptor limit to the hard one and reads both
    /// limits; `max_mappings` lowers the mapping budget (tests, or a
    /// workstation shared with other mapping-hungry processes).
    pub fn at_start(max_mappings: Option<usize>) -> Budget {
        let kernel_maps = std::fs::read_to_string("/proc/sys/vm/max_map_count")
            .ok()
            .and_then(|s| s.trim().parse::<usize>().ok())
            .unwrap_or(65_530);
        let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit/setrlimit with a valid struct.
        let max_fds = unsafe {
            if libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) == 0 {
                if r.rlim_cur < r.rlim_max {
                    let raised = libc::rlimit { rlim_cur: r.rlim_max, rlim_max: r.rlim_max };
                    if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                        r = raised;
                    }
                }
                usize::try_from(r.rlim_cur).unwrap_or(usize::MAX)
            } else {
                1024
            }
        };
        Budget { max_maps: max_mappings.map_or(kernel_maps, |m| m.min(kernel_maps)), max_fds }
    }

    /// Mappings and descriptors the process holds now.
    pub fn in_use() -> (usize, usize) {
        let maps = std::fs::read("/proc/self/maps")
            .map(|b| b.iter().filter(|&&c| c == b'\n').count())
            .unwrap_or(0);
        let fds = std::fs::read_dir(Path::new("/proc/self/fd")).map(|d| d.count()).unwrap_or(0);
        (maps, fds)
    }

    /// Refuses `what` (an experiment, a stream) unless the reserve of
    /// both is free.
    pub fn check(&self, what: &str) -> Result<(), String> {
        let (maps, fds) = Budget::in_use();
        if maps + RESERVE_MAPS > self.max_maps {
            return Err(self.refusal_maps(what, maps));
        }
        if fds + RESERVE_FDS > self.max_fds {
            return Err(format!(
                "refusing {what}: the daemon holds {fds} file descriptors, and its limit is {} \
                    (RLIMIT_NOFILE; raise the hard limit, e.g. `ulimit -n`, before `raed start`)",
                self.max_fds
            ));
        }
        Ok(())
    }
}

impl Budget {
    /// The refusal of `what`, which would leave the daemon holding `maps`
    /// mappings.
    pub fn refusal_maps(&self, what: &str, maps: usize) -> String {
        format!(
            "refusing {what}: the daemon would hold {maps} memory mappings, and the budget is {} \
                with {RESERVE_MAPS} kept free (vm.max_map_count{}); close experiments or streams, \
                select fewer archives, or raise vm.max_map_count",
            self.max_maps,
            if self.max_maps < kernel_max_maps() { ", lowered by --max-mappings" } else { "" }
        )
    }
}

fn kernel_max_maps() -> usize {
    std::fs::read_to_string("/proc/sys/vm/max_map_count")
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(65_530)
}
