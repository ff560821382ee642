//! `rae-actor`: see [`raed_actors::cli`].

fn main() -> std::process::ExitCode {
    raed_actors::cli::main_from(std::env::args_os())
}
