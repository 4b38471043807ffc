//! `exo-hmi`: the therapist's station, a web page served from exod's live streams. See the
//! crate documentation of `exo_hmi` and docs/hmi.md.

use std::io::BufRead;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use clap::{Parser, Subcommand};
use exo_client_common::connect::{domain, parse_prefix, quiet_iceoryx2_logs};
use exo_client_common::signals::termination_flag;
use exo_hmi::audit::Audit;
use exo_hmi::auth::{Role, Users};
use exo_hmi::profiles::Store;
use exo_hmi::rig::Rig;
use exo_hmi::server::{self, Hmi};
use exo_ipc_types::bus::Namespace;
use exo_ipc_types::domain::{Domain, DomainError};

#[derive(Parser)]
#[command(
    name = "exo-hmi",
    version,
    about = "The therapist's station: exod's live state, a STOP, patient profiles, in a web page.",
    after_help = "Exit status: 0 stopped by SIGTERM/SIGINT, 1 cannot listen, 2 bad arguments or files, \
                  3 this user cannot reach exod (its iceoryx2 domain or its command socket is another user's).",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Cmd>,
    #[command(flatten)]
    serve: Serve,
}

#[derive(clap::Args)]
struct Serve {
    /// Address and port to listen on (port 0 picks a free one). The default is the loopback:
    /// expose it on the rig's LAN only behind a TLS proxy (docs/hmi.md).
    #[arg(long, value_name = "ADDR:PORT", default_value = "127.0.0.1:8080")]
    listen: SocketAddr,
    /// Service-name prefix of the exod to show.
    #[arg(long, default_value = "exo", value_parser = parse_prefix)]
    prefix: Namespace,
    /// exod's runtime directory (default: $EXO_RUNTIME_DIR, else /run/exo if it exists, else
    /// $XDG_RUNTIME_DIR/exo).
    #[arg(long, value_name = "DIR")]
    runtime_dir: Option<PathBuf>,
    /// exod's config file: the spring stiffness (interaction torque) and the rig's limits.
    #[arg(long, value_name = "FILE", default_value = "/etc/exo/exod.toml")]
    exod_config: PathBuf,
    /// The patient profiles' directory (created if missing).
    #[arg(long, value_name = "DIR", default_value = "/var/lib/exo/patients")]
    data_dir: PathBuf,
    /// The users file (`exo-hmi add-user` writes it); missing: no logins, the viewer's page only.
    #[arg(long, value_name = "FILE", default_value = "/var/lib/exo/hmi-users")]
    users: PathBuf,
    /// The audit file, appended to.
    #[arg(long, value_name = "FILE", default_value = "/var/log/exo/hmi-audit.log")]
    audit: PathBuf,
    /// Mark the session cookie `Secure` (when browsers reach exo-hmi through a TLS proxy).
    #[arg(long)]
    secure_cookie: bool,
    /// Log filter: a level (error, warn, info, debug, trace) and/or TARGET=LEVEL pairs,
    /// comma-separated (default: $RUST_LOG, else info); to the journal under systemd.
    #[arg(long, value_name = "FILTER")]
    log_level: Option<String>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Add or replace a user in the users file; the password is the first line of stdin.
    AddUser {
        /// The users file.
        #[arg(long, value_name = "FILE", default_value = "/var/lib/exo/hmi-users")]
        users: PathBuf,
        /// `therapist` or `engineer` (a viewer needs no account).
        #[arg(long, value_parser = Role::parse)]
        role: Role,
        /// Login name ([A-Za-z0-9._-], 1..=32).
        name: String,
    },
}

fn add_user(users: &std::path::Path, role: Role, name: &str) -> ExitCode {
    let mut password = String::new();
    if let Err(e) = std::io::stdin().lock().read_line(&mut password) {
        eprintln!("exo-hmi: reading the password from stdin: {e}");
        return ExitCode::from(2);
    }
    let password = password.trim_end_matches(['\n', '\r']);
    match Users::add(users, name, role, password) {
        Ok(()) => {
            println!("exo-hmi: {name} ({}) written to {}", role.name(), users.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("exo-hmi: {e}");
            ExitCode::from(2)
        }
    }
}

/// Whether this user can reach exod: its iceoryx2 domain is this user's and its command socket
/// (if exod has made it) is writable. Not yet made is fine: exod may start later.
fn reachable(domain: &Domain) -> Result<(), String> {
    if let Err(e @ DomainError::WrongUser { .. }) = domain.check_iceoryx2_access() {
        return Err(format!("cannot reach exod: {e}"));
    }
    let socket = domain.socket_path();
    match nix::unistd::access(&socket, nix::unistd::AccessFlags::W_OK) {
        Err(nix::errno::Errno::EACCES) => Err(format!(
            "cannot reach exod's command socket {} as uid {}: it is for exod's group; run exo-hmi as exod's \
             user (systemd/exo-hmi.service: User=exo)",
            socket.display(),
            nix::unistd::geteuid()
        )),
        _ => Ok(()),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(Cmd::AddUser { users, role, name }) = &cli.command {
        return add_user(users, *role, name);
    }
    let a = cli.serve;
    if let Err(e) = exo_log::init("exo-hmi", a.log_level.as_deref()) {
        exo_log::fatal("exo-hmi", exo_log::current_sink(), &e.to_string());
        return ExitCode::from(2);
    }
    quiet_iceoryx2_logs();
    let fail = |e: &dyn std::fmt::Display| {
        eprintln!("exo-hmi: {e}");
        ExitCode::from(2)
    };
    let domain = match domain(a.runtime_dir, a.prefix) {
        Ok(d) => d,
        Err(e) => return fail(&e),
    };
    if let Err(e) = reachable(&domain) {
        eprintln!("exo-hmi: {e}");
        return ExitCode::from(3);
    }
    let rig = match Rig::load(&a.exod_config) {
        Ok(r) => r,
        Err(e) => return fail(&e),
    };
    let users = match Users::load(&a.users) {
        Ok(u) => u,
        Err(e) => return fail(&e),
    };
    if users.is_empty() {
        tracing::warn!(users = %a.users.display(), "no users: only the viewer's page (live view, STOP) works");
    }
    let audit = match Audit::open(&a.audit) {
        Ok(x) => x,
        Err(e) => return fail(&format!("audit file {}: {e}", a.audit.display())),
    };
    let profiles = match Store::open(&a.data_dir) {
        Ok(s) => s,
        Err(e) => return fail(&e),
    };
    let stop = match termination_flag() {
        Ok(s) => s,
        Err(e) => return fail(&format!("cannot install the signal handlers: {e}")),
    };
    let (listener, bound) = match server::bind(a.listen) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("exo-hmi: {}: {e}", a.listen);
            return ExitCode::FAILURE;
        }
    };
    let hmi = Arc::new(Hmi::new(domain, rig, users, audit, profiles, a.secure_cookie));
    let bus = {
        let (hmi, stop) = (hmi.clone(), stop.clone());
        std::thread::Builder::new()
            .name("hmi-bus".into())
            .spawn(move || exo_hmi::live::run(&hmi.domain, &hmi.rig, &hmi.live, &stop))
    };
    let bus = match bus {
        Ok(b) => b,
        Err(e) => return fail(&format!("cannot start the bus thread: {e}")),
    };
    // The one line on stdout: where to point the browser (tests read the port chosen for port 0).
    println!("exo-hmi: listening on http://{bound} ({}/state)", hmi.domain.ns().prefix());
    server::serve(&hmi, listener, &stop);
    let _ = bus.join();
    ExitCode::SUCCESS
}
