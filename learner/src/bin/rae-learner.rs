//! `rae-learner`: see [`raed_learner::cli`].

fn main() -> std::process::ExitCode {
    raed_learner::cli::main_from(std::env::args_os())
}
