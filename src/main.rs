fn main() -> std::process::ExitCode {
    magservo::cli::main()
}
