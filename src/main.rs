fn main() -> std::process::ExitCode {
    organflow::cli::main()
}
