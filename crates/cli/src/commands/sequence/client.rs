//! The service's HTTP API as `sequence run` uses it: `GET /status` and `POST /profile`, the
//! same requests any client makes (so every check of the API applies to the sequence too).
//! One exchange per connection (`Connection: close`), on loopback.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, bail};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The fields of `GET /status` the run follows (the rest is ignored).
#[derive(Debug, Clone, serde::Deserialize)]
pub(super) struct StatusView {
    /// The fused rate in force, rad/s.
    pub rate_rad_s: Option<f64>,
    /// Its u, rad/s.
    pub uncertainty_rad_s: Option<f64>,
    /// Its age from its window's end, s.
    pub estimate_age_s: Option<f64>,
    /// The profile being run, as `/status` summarises it.
    pub profile: ProfileView,
    /// The latched quick stop.
    pub quick_stop: Option<serde_json::Value>,
    /// Every safety check was clear and the drive is being (or was) enabled.
    pub armed: bool,
    /// Shutting down.
    pub stopping: bool,
    /// The drive's state label.
    pub drive_state: String,
}

/// The fields of `/status`'s profile summary the run follows.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub(super) struct ProfileView {
    /// Its segments.
    pub segments: usize,
    /// SHA-256 of its JSON: which profile it is.
    pub sha256: String,
    /// Its running segment, `None` once finished.
    pub segment: Option<usize>,
}

/// The answer to an accepted `POST /profile` (202): the accepted profile's SHA-256, the one
/// `/status` shows in its profile summary (and `GET /profile` as its `ETag`).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub(super) struct Accepted {
    /// SHA-256 of the profile's JSON, as the service serialised it.
    pub sha256: String,
}

impl Accepted {
    /// Parses the body of a 202 answer to `POST /profile`.
    pub fn parse(body: &str) -> anyhow::Result<Accepted> {
        serde_json::from_str(body)
            .with_context(|| format!("POST /profile: the answer has no profile hash: {body:?}"))
    }
}

/// Where `/status` stands against the profile this client posted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Shows {
    /// Not yet: the status still shows the profile before it (it is published once a cycle,
    /// so it may lag the answer).
    NotYet,
    /// Ours.
    Ours,
    /// Another one, after ours: ours was stopped or replaced.
    Replaced,
}

/// The profile this client posted, followed in `/status` by its SHA-256.
#[derive(Debug, Clone)]
pub(super) struct Posted {
    sha256: String,
    shown: bool,
}

impl Posted {
    /// Follows the profile `answer` (the 202's body) accepted.
    pub fn new(answer: &str) -> anyhow::Result<Posted> {
        Ok(Posted {
            sha256: Accepted::parse(answer)?.sha256,
            shown: false,
        })
    }

    /// Where the status's profile `p` stands.
    pub fn check(&mut self, p: &ProfileView) -> Shows {
        if p.sha256 == self.sha256 {
            self.shown = true;
            Shows::Ours
        } else if self.shown {
            Shows::Replaced
        } else {
            Shows::NotYet
        }
    }
}

/// The API of the service started in this process.
#[derive(Debug, Clone)]
pub(super) struct Api {
    pub addr: SocketAddr,
    pub token: Option<String>,
}

/// How long one exchange may take.
const TIMEOUT: Duration = Duration::from_secs(5);

impl Api {
    /// `GET /status`.
    pub async fn status(&self) -> anyhow::Result<StatusView> {
        let (code, body) = self.exchange("GET", "/status", None).await?;
        if code != 200 {
            bail!("GET /status: status {code}: {}", body.trim());
        }
        serde_json::from_str(&body).with_context(|| format!("GET /status: body {body:?}"))
    }

    /// `POST path` with a JSON body: the status code and the body.
    pub async fn post(&self, path: &str, body: &str) -> anyhow::Result<(u16, String)> {
        self.exchange("POST", path, Some(body)).await
    }

    async fn exchange(
        &self,
        method: &str,
        path: &str,
        body: Option<&str>,
    ) -> anyhow::Result<(u16, String)> {
        let mut req = format!(
            "{method} {path} HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n",
            self.addr
        );
        if let Some(t) = &self.token {
            req += &format!("Authorization: Bearer {t}\r\n");
        }
        if let Some(b) = body {
            req += &format!(
                "Content-Type: application/json\r\nContent-Length: {}\r\n",
                b.len()
            );
        }
        req += "\r\n";
        req += body.unwrap_or("");
        let go = async {
            let mut s = tokio::net::TcpStream::connect(self.addr).await?;
            s.write_all(req.as_bytes()).await?;
            let mut raw = Vec::new();
            s.read_to_end(&mut raw).await?;
            Ok::<_, std::io::Error>(raw)
        };
        let raw = tokio::time::timeout(TIMEOUT, go)
            .await
            .map_err(|_| anyhow::anyhow!("{method} {path}: no answer within {TIMEOUT:?}"))?
            .with_context(|| format!("{method} {path} to {}", self.addr))?;
        parse_response(&raw).with_context(|| format!("{method} {path}: bad answer"))
    }
}

/// The status code and the body of an HTTP/1.1 response (chunked or not).
fn parse_response(raw: &[u8]) -> anyhow::Result<(u16, String)> {
    let Some(split) = raw.windows(4).position(|w| w == b"\r\n\r\n") else {
        bail!("no end of headers in {} bytes", raw.len());
    };
    let head = String::from_utf8_lossy(&raw[..split]);
    let mut lines = head.split("\r\n");
    let first = lines.next().unwrap_or_default();
    let code: u16 = first
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .with_context(|| format!("status line {first:?}"))?;
    let chunked = lines.any(|l| {
        l.split_once(':').is_some_and(|(k, v)| {
            k.trim().eq_ignore_ascii_case("transfer-encoding")
                && v.trim().eq_ignore_ascii_case("chunked")
        })
    });
    let mut body = &raw[split + 4..];
    let owned;
    if chunked {
        owned = dechunk(body).context("a bad chunked body")?;
        body = &owned;
    }
    Ok((code, String::from_utf8_lossy(body).into_owned()))
}

fn dechunk(mut b: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    loop {
        let eol = b.windows(2).position(|w| w == b"\r\n")?;
        let size = std::str::from_utf8(&b[..eol]).ok()?;
        let size = usize::from_str_radix(size.split(';').next()?.trim(), 16).ok()?;
        b = &b[eol + 2..];
        if size == 0 {
            return Some(out);
        }
        out.extend_from_slice(b.get(..size)?);
        b = b.get(size + 2..)?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn responses_plain_and_chunked() {
        let r = b"HTTP/1.1 202 Accepted\r\ncontent-length: 3\r\n\r\nok\n";
        assert_eq!(parse_response(r).unwrap(), (202, "ok\n".to_string()));
        let r = b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n3\r\nabc\r\n2\r\nde\r\n0\r\n\r\n";
        assert_eq!(parse_response(r).unwrap(), (200, "abcde".to_string()));
        assert!(parse_response(b"HTTP/1.1 200 OK\r\n").is_err());
        assert!(parse_response(b"garbage\r\n\r\n").is_err());
        let bad = b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\nzz\r\n";
        assert!(parse_response(bad).is_err());
    }

    fn view(sha256: &str, segments: usize) -> ProfileView {
        ProfileView {
            segments,
            sha256: sha256.into(),
            segment: Some(0),
        }
    }

    #[test]
    fn the_posted_profile_is_followed_by_the_answers_hash() {
        let ours = "ab".repeat(32);
        let answer = format!(r#"{{"accepted":true,"sha256":"{ours}","segments":3,"bytes":90}}"#);
        assert_eq!(
            Accepted::parse(&answer).unwrap(),
            Accepted {
                sha256: ours.clone()
            }
        );
        let mut p = Posted::new(&answer).unwrap();
        // Before the status shows it: the old profile, even one with as many segments.
        assert_eq!(p.check(&view("00", 3)), Shows::NotYet);
        assert_eq!(p.check(&view("00", 1)), Shows::NotYet);
        assert_eq!(p.check(&view(&ours, 3)), Shows::Ours);
        assert_eq!(p.check(&view(&ours, 3)), Shows::Ours);
        // Once shown, any other profile (even with the same segment count) replaced it.
        assert_eq!(p.check(&view("cd", 3)), Shows::Replaced);
        // An answer without the hash (an older service) is an error, not a guess.
        let err = Posted::new("profile accepted\n").unwrap_err();
        assert!(format!("{err:#}").contains("no profile hash"), "{err:#}");
    }
}
