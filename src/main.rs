use clap::Parser;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `facecal … | head`: when the reader of stdout goes away, `println!` fails with a broken
/// pipe. End quietly with the shell's status for SIGPIPE (141), like other Unix tools, instead
/// of a panic message. (Restoring SIGPIPE's default action instead would also kill facecal
/// when an external tracker process dies, which must be a clear error.)
fn quiet_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.starts_with("failed printing to stdout") && msg.contains("Broken pipe") {
            std::process::exit(141);
        }
        default(info)
    }));
}

fn main() -> std::process::ExitCode {
    quiet_broken_pipe();
    let cli = facecal::cli::Cli::parse();
    facecal::cli::progress::init_logging(&cli.log);
    match facecal::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<facecal::cli::Interrupted>().is_some() => {
            eprintln!("interrupted");
            std::process::ExitCode::from(130)
        }
        Err(e) => {
            // The chain of causes, each once: an error whose message already quotes its
            // source (e.g. `file: No such file or directory`) does not repeat it.
            let mut msg = e.to_string();
            for cause in e.chain().skip(1) {
                let c = cause.to_string();
                if !msg.contains(&c) {
                    msg = format!("{msg}: {c}");
                }
            }
            eprintln!("error: {msg}");
            std::process::ExitCode::FAILURE
        }
    }
}
