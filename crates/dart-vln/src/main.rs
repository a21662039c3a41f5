//! The `dart-vln` binary: the command line of the `dart_vln` library.

fn main() -> std::process::ExitCode {
    dart_vln::run_cli(std::env::args_os())
}
