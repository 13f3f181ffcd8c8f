//! `ratebench run`: the service (links, estimator, control loop, metrics, HTTP API) until
//! SIGINT or SIGTERM, then a controlled stop (deceleration under the acceleration limit, drive
//! disabled) and exit 0.
//!
//! - `ratebench run --config bench.toml`: the links of the config's `[service]` section.
//! - `ratebench run --virtual [--virtual-config devices/virtual-bench.toml] [--config bench.toml]`:
//!   starts the virtual bench (by default the one embedded in the binary) in this process and connects to it over its ptys (the KVH IMU, and
//!   the CAN nodes behind a virtual slcan adapter); `--config` then only supplies the `[service]`
//!   settings (the links come from the bench).
//! - `--scpi-listen 127.0.0.1:5025` also serves SCPI (`docs/scpi.md`), with either. SCPI's
//!   `SEQuence:RUN` runs rate-test sequences in this process, as `ratebench sequence run`
//!   does, against this service's HTTP API ([`super::sequence::job::Jobs`]). With
//!   `--virtual`, a virtual DUT (`--virtual-dut`, or the default one) runs on its own pty
//!   beside the bench, and those sequences read it in place of their `dut.link.path`. A
//!   `canopen-tpdo` DUT is read through a tap on the service's CAN link (put into its links
//!   here, with `[service.can]`); with `--virtual`, a virtual CAN DUT node of the same true
//!   parameters joins the bench's bus for each such sequence.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use ratebench_core::BenchConfig;
use ratebench_devices::{CanBusChoice, DutConfig, VirtualDut};
use ratebench_estimator::build;
use ratebench_service::config::Settings;
use ratebench_service::links::Links;
use ratebench_service::prometheus::Registry;
use ratebench_service::{RecordOptions, RunOptions, SequenceJobs};

use super::sequence::job::{CanDutSide, Jobs, ServiceTarget, VirtualDutLink};

/// Flags of `ratebench run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML) naming the links.
    #[arg(long, required_unless_present = "virtual_bench")]
    pub config: Option<PathBuf>,
    /// Start the virtual bench in this process and run against it.
    #[arg(long = "virtual")]
    pub virtual_bench: bool,
    /// The virtual bench's profile (with `--virtual`); default: the one embedded in the
    /// binary (`ratebench virtual-bench --print-config DIR` writes it out for editing).
    #[arg(long)]
    pub virtual_config: Option<PathBuf>,
    /// The virtual DUT's true parameters (TOML, with `--virtual`; default: those of
    /// `sequence run --virtual`): a second gyro on its own pty (`<links>/dut`), which the
    /// sequences started over SCPI read.
    #[arg(long, requires = "virtual_bench")]
    pub virtual_dut: Option<PathBuf>,
    /// Listen address of /metrics and the HTTP API (overrides the config).
    #[arg(long)]
    pub listen: Option<String>,
    /// Serve SCPI on this address (`host:port`, e.g. 127.0.0.1:5025; docs/scpi.md): the
    /// `[service.scpi]` section's `listen`, its other keys kept or defaulted.
    #[arg(long)]
    pub scpi_listen: Option<String>,
    /// Record every raw frame and the estimates into this folder (new or empty, unless
    /// `--force`).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// With `--record`: record into a folder that is not empty, over its recording files.
    #[arg(long, requires = "record")]
    pub force: bool,
    /// Rate profile (TOML) to run from the start (overrides `service.profile`; default: hold).
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// File holding the HTTP API's bearer token (overrides `service.token`; surrounding white
    /// space is dropped). Required when listening off loopback.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
}

/// Installs the SIGTERM handler now (so no signal is missed while the service starts) and
/// returns a future that completes on SIGINT or SIGTERM.
fn signal() -> impl std::future::Future<Output = ()> + Send {
    use tokio::signal::unix::{SignalKind, signal};
    let term = signal(SignalKind::terminate());
    let int = signal(SignalKind::interrupt());
    async move {
        match (term, int) {
            (Ok(mut term), Ok(mut int)) => {
                tokio::select! {
                    _ = int.recv() => tracing::info!("SIGINT"),
                    _ = term.recv() => tracing::info!("SIGTERM"),
                }
            }
            (Err(e), _) | (_, Err(e)) => {
                tracing::warn!("cannot watch SIGTERM/SIGINT ({e}); falling back to Ctrl-C only");
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
}

/// The command line's overrides of the `[service]` section.
struct Overrides {
    listen: Option<String>,
    scpi_listen: Option<String>,
    profile: Option<PathBuf>,
    token: Option<String>,
}

/// Refuses a token file that its group or others may read or write (as ssh does with keys).
fn check_token_file_mode(p: &std::path::Path) -> anyhow::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(p)
        .with_context(|| format!("reading the token file {}", p.display()))?
        .permissions()
        .mode();
    if mode & 0o077 != 0 {
        anyhow::bail!(
            "the token file {} has mode {:04o}: group and others may access it; \
             allowed: no access for group and others (chmod 600 {})",
            p.display(),
            mode & 0o7777,
            p.display()
        );
    }
    Ok(())
}

impl Overrides {
    fn from_args(args: &Args) -> anyhow::Result<Self> {
        let token = match &args.token_file {
            None => None,
            Some(p) => {
                check_token_file_mode(p)?;
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading the token file {}", p.display()))?;
                Some(text.trim().to_string())
            }
        };
        let profile = match &args.profile {
            None => None,
            Some(p) => Some(
                std::path::absolute(p).with_context(|| format!("the profile {}", p.display()))?,
            ),
        };
        Ok(Overrides {
            listen: args.listen.clone(),
            scpi_listen: args.scpi_listen.clone(),
            profile,
            token,
        })
    }

    /// Applies the overrides and checks the result as the config itself is checked.
    fn apply(self, settings: Settings) -> anyhow::Result<Settings> {
        if self.listen.is_none()
            && self.scpi_listen.is_none()
            && self.profile.is_none()
            && self.token.is_none()
        {
            return Ok(settings);
        }
        let mut service = settings.service;
        if let Some(l) = self.listen {
            service.listen = l;
        }
        if let Some(l) = self.scpi_listen {
            service.scpi.get_or_insert_default().listen = l;
        }
        if let Some(p) = self.profile {
            service.profile = Some(p);
        }
        if let Some(t) = self.token {
            service.token = Some(t);
        }
        Ok(Settings::new(settings.bench, service)?)
    }
}

/// Refuses a configuration that gives the service nothing to do: no link at all (it would
/// run forever reading nothing), or a CAN bus without its link.
fn check_links(path: &std::path::Path, settings: &Settings) -> anyhow::Result<()> {
    let svc = &settings.service;
    if svc.serial.is_empty() && svc.can.is_none() {
        anyhow::bail!(
            "{}: [service] configures no link (no [[service.serial]] and no [service.can]): \
             the service would read nothing and command no drive; add the bench's links, or \
             run --virtual",
            path.display()
        );
    }
    if svc.can.as_ref().is_some_and(|c| c.link.is_none()) {
        anyhow::bail!(
            "{}: [service.can] has no `link`: set link = {{ transport = \"socketcan\", interface = \"can0\" }} or an slcan adapter",
            path.display()
        );
    }
    Ok(())
}

/// The service's settings and links (the command line's overrides applied), the virtual bench
/// behind them if any, and the configuration a recording keeps.
struct Bench {
    settings: Settings,
    links: Links,
    bench: Option<ratebench_devices::VirtualBench>,
    /// The effective configuration text, and the file it derives from.
    config_text: String,
    config_path: PathBuf,
    /// The embedded virtual bench's files, kept until the run ends (a recording reads them).
    embedded: Option<ratebench_virtual::embedded::Materialized>,
}

/// Starts the virtual bench (with `--virtual`) or reads the config's links, and applies the
/// overrides.
async fn start_bench(args: &Args, overrides: Overrides) -> anyhow::Result<Bench> {
    if args.virtual_bench {
        let mut embedded = None;
        let service = match &args.config {
            Some(p) => BenchConfig::load(p)?.service,
            None => None,
        };
        let v = match &args.virtual_config {
            Some(p) => ratebench_virtual::start_virtual(p, service, CanBusChoice::FromConfig)
                .await
                .with_context(|| format!("starting the virtual bench of {}", p.display()))?,
            None => {
                let (v, files) =
                    ratebench_virtual::start_embedded(service, CanBusChoice::FromConfig)
                        .await
                        .context("starting the embedded virtual bench")?;
                embedded = Some(files);
                v
            }
        };
        let settings = overrides.apply(v.settings)?;
        return Ok(Bench {
            settings,
            links: v.links,
            bench: Some(v.bench),
            config_text: v.config_text,
            config_path: v.config_path,
            embedded,
        });
    }
    let path = args
        .config
        .clone()
        .context("--config is required without --virtual")?;
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let bench = ratebench_estimator::load_config(&path)?;
    let settings = overrides.apply(Settings::from_bench(bench)?)?;
    check_links(&path, &settings)?;
    let links = Links::from_settings(&settings);
    Ok(Bench {
        settings,
        links,
        bench: None,
        config_text: text,
        config_path: path,
        embedded: None,
    })
}

/// The runner of the sequences started over SCPI, reaching the service through the API's
/// `listener` (its loopback address when it listens on all of them), and reading the virtual
/// DUT `dut` in place of their serial link if there is one, and a CAN DUT through `can`.
fn sequence_jobs(
    listener: &tokio::net::TcpListener,
    settings: &Settings,
    dut: Option<&(VirtualDut, DutConfig)>,
    can: Option<CanDutSide>,
) -> anyhow::Result<Arc<Jobs>> {
    let mut addr = listener.local_addr().context("the API's address")?;
    if addr.ip().is_unspecified() {
        addr.set_ip(match addr {
            std::net::SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
            std::net::SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
        });
    }
    let target = ServiceTarget {
        addr,
        token: settings.service.token.clone(),
        control: settings.service.control,
        window_s: settings.window_us() as f64 * 1e-6,
    };
    let link = dut.map(|(d, cfg)| VirtualDutLink {
        path: d.path().to_path_buf(),
        config: cfg.clone(),
    });
    Ok(Arc::new(Jobs::new(
        tokio::runtime::Handle::current(),
        target,
        link,
        can,
    )))
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        let stop = signal();
        if let Some(dir) = &args.record {
            ratebench_service::record::check_record_dir(dir, args.force)?;
        }
        let overrides = Overrides::from_args(&args)?;
        let dut_config = match &args.virtual_dut {
            Some(p) => {
                let t = std::fs::read_to_string(p)
                    .with_context(|| format!("reading {}", p.display()))?;
                Some(DutConfig::from_toml(&t, &p.display().to_string())?)
            }
            None => args.virtual_bench.then(DutConfig::default),
        };
        // `embedded` first: dropped after the bench, as at the end.
        let Bench {
            embedded,
            settings,
            mut links,
            bench,
            config_text,
            config_path,
        } = start_bench(&args, overrides).await?;
        // The virtual DUT beside the virtual bench (a `canopen` one only joins the bus, for
        // the CAN DUT sequences started over SCPI).
        let dut = match (&bench, dut_config.clone()) {
            (Some(_), Some(cfg)) if cfg.format == ratebench_devices::DutFormat::Canopen => None,
            (Some(b), Some(cfg)) => {
                let d = VirtualDut::start(cfg.clone(), b.truth(), &b.link_dir().join("dut"))
                    .context("starting the virtual DUT")?;
                tracing::info!(path = %d.path().display(), "virtual DUT");
                Some((d, cfg))
            }
            _ => None,
        };
        let estimator = build(settings.service.estimator.method, &settings.bench)?;
        // With SCPI, the API's listener is bound here: the sequences started over SCPI reach
        // the service through it.
        let listener = match &settings.service.scpi {
            Some(_) => Some(
                tokio::net::TcpListener::bind(settings.listen)
                    .await
                    .with_context(|| format!("cannot listen on {}", settings.listen))?,
            ),
            None => None,
        };
        let jobs = match &listener {
            Some(listener) => {
                // A CAN DUT is read through a tap on the service's CAN link, put there
                // before the service starts.
                let can = settings.service.can.is_some().then(|| {
                    let tap = links
                        .can_tap
                        .get_or_insert_with(ratebench_service::dut_tap::CanTap::new)
                        .clone();
                    CanDutSide::new(tap, settings.clone(), bench.as_ref(), dut_config)
                });
                Some(sequence_jobs(listener, &settings, dut.as_ref(), can)?)
            }
            None => None,
        };
        let record = args.record.clone().map(|dir| RecordOptions {
            dir,
            config_text,
            config_path,
        });
        let result = ratebench_service::run_with(
            settings,
            links,
            estimator,
            Registry::new(),
            RunOptions { listener, record },
            jobs.clone().map(|j| j as Arc<dyn SequenceJobs>),
            stop,
        )
        .await;
        if let Some(j) = &jobs {
            j.finish(std::time::Duration::from_secs(30)).await;
        }
        if let Some((d, _)) = dut {
            d.shutdown();
        }
        if let Some(b) = bench {
            b.shutdown().await;
        }
        drop(embedded);
        let report = result?;
        if report.record_dropped > 0 {
            tracing::warn!(
                dropped = report.record_dropped,
                "the recorder dropped entries: the recording will not replay bit for bit"
            );
        }
        if !report.drive_disabled {
            return Err(DriveNotDisabled.into());
        }
        Ok(())
    })
}

/// The service stopped, but the drive could not be confirmed disabled (it was lost, or never
/// reported switch on disabled): `ratebench run` exits with [`DriveNotDisabled::EXIT_CODE`].
#[derive(Debug, Clone, Copy)]
pub struct DriveNotDisabled;

impl std::fmt::Display for DriveNotDisabled {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the drive could not be confirmed disabled (exit status {})",
            Self::EXIT_CODE
        )
    }
}

impl std::error::Error for DriveNotDisabled {}

impl DriveNotDisabled {
    /// The exit status of `ratebench run` when the drive could not be confirmed disabled.
    pub const EXIT_CODE: u8 = 3;
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    fn settings() -> Settings {
        let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
        let path = std::path::Path::new(root).join("crates/simulator/examples/bench.toml");
        let mut bench = BenchConfig::load(&path).unwrap();
        // A bench with no links of its own is enough for the [service] checks.
        bench.service = None;
        Settings::from_bench(bench).unwrap()
    }

    fn args(extra: &[&str]) -> Args {
        let mut argv = vec!["run", "--virtual"];
        argv.extend_from_slice(extra);
        Cli::parse_from(argv).args
    }

    #[test]
    fn token_file_and_profile_override_the_config() {
        let dir = tempfile::tempdir().unwrap();
        let token = dir.path().join("token");
        std::fs::write(&token, "  abcdefgh1234\n").unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).unwrap();
        let profile = dir.path().join("p.toml");
        std::fs::write(&profile, "[[segment]]\nkind = \"constant\"\nrate = 0.5\n").unwrap();
        let a = args(&[
            "--listen",
            "0.0.0.0:0",
            "--token-file",
            token.to_str().unwrap(),
            "--profile",
            profile.to_str().unwrap(),
        ]);
        let s = Overrides::from_args(&a).unwrap().apply(settings()).unwrap();
        assert_eq!(s.service.token.as_deref(), Some("abcdefgh1234"));
        assert!(!s.listen.ip().is_loopback());
        assert_eq!(s.profile, ratebench_core::profile::Profile::constant(0.5));
    }

    #[test]
    fn a_token_file_readable_by_group_or_others_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let token = dir.path().join("token");
        std::fs::write(&token, "abcdefgh1234\n").unwrap();
        for mode in [0o644, 0o640, 0o604, 0o620] {
            std::fs::set_permissions(&token, std::fs::Permissions::from_mode(mode)).unwrap();
            let a = args(&["--token-file", token.to_str().unwrap()]);
            let e = Overrides::from_args(&a).err().expect("refused");
            let text = e.to_string();
            assert!(
                text.contains(&format!("{mode:04o}")) && text.contains("chmod 600"),
                "{mode:o}: {text}"
            );
        }
        std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o400)).unwrap();
        let a = args(&["--token-file", token.to_str().unwrap()]);
        assert!(Overrides::from_args(&a).is_ok());
    }

    #[test]
    fn a_config_without_links_is_refused() {
        let path = std::path::Path::new("bench.toml");
        let e = check_links(path, &settings()).unwrap_err().to_string();
        assert!(
            e.contains("bench.toml") && e.contains("no link") && e.contains("[[service.serial]]"),
            "{e}"
        );
    }

    #[test]
    fn a_startup_profile_beyond_the_limits_is_refused_naming_the_key_and_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let profile = dir.path().join("fast.toml");
        std::fs::write(&profile, "[[segment]]\nkind = \"constant\"\nrate = 100.0\n").unwrap();
        let a = args(&["--profile", profile.to_str().unwrap()]);
        let e = Overrides::from_args(&a)
            .unwrap()
            .apply(settings())
            .unwrap_err()
            .to_string();
        let limit = settings().service.control.max_rate_rad_s;
        assert!(
            e.contains("service.profile")
                && e.contains("fast.toml")
                && e.contains("rate = 100 rad/s")
                && e.contains(&format!("service.control.max_rate_rad_s = {limit}")),
            "{e}"
        );
        // Within the limits: taken.
        std::fs::write(&profile, "[[segment]]\nkind = \"constant\"\nrate = 0.5\n").unwrap();
        assert!(Overrides::from_args(&a).unwrap().apply(settings()).is_ok());
    }

    #[test]
    fn off_loopback_without_a_token_is_refused_and_a_missing_token_file_named() {
        let a = args(&["--listen", "0.0.0.0:0"]);
        let e = Overrides::from_args(&a)
            .unwrap()
            .apply(settings())
            .unwrap_err();
        assert!(e.to_string().contains("service.token"), "{e}");
        let a = args(&["--token-file", "/nonexistent/token"]);
        let e = Overrides::from_args(&a).err().unwrap();
        assert!(format!("{e:#}").contains("/nonexistent/token"), "{e:#}");
    }
}
