//! Per-run credentials and the zenoh security configuration of every role.
//!
//! [`generate`] writes, for one run of N agents, into one directory:
//!
//! | file | what | mode |
//! |---|---|---|
//! | `ca.cert.pem` | the run's certificate authority (its key is never written) | 0644 |
//! | `<role>.cert.pem`, `<role>.key.pem` | the role's certificate (CN = role name) and key | 0644, 0600 |
//! | `<role>.dict` | `user:password` of every role that may dial this one | 0600 |
//! | `<role>.json5` | the role's zenoh config: mutual TLS, user/password, the run's ACL | 0600 |
//! | `keys.json` | [`Manifest`]: run, N, roles, validity | 0644 |
//! | `http.token` | the run's HTTP reader token: what Prometheus and operators present to read `/state` and `/metrics` | 0600 |
//! | `http.sha256` | its SHA-256 (hex): what every role holds to check it | 0644 |
//!
//! Roles are `plant`, `agent-<i>` and `dashboard`. A process is started with
//! `--zenoh-config <dir>/<role>.json5` and `quic/…` endpoints. A role started on a key
//! set's config requires the reader token on its HTTP reads ([`http_digest_for`]); a
//! role's container needs its own files, `ca.cert.pem`, `keys.json` and `http.sha256`
//! ([`Role::files`]), never another role's key or the token.
//!
//! **Identity is the certificate.** Mutual TLS tells both ends of every link the other's
//! common name, and the ACL's subjects are common names. User/password is a second factor
//! checked by the accepting side only (zenoh 1.10: the dialer learns no username), and an
//! acceptor holds its dialers' passwords in its dictionary; so a password alone never
//! grants an identity here, a key signed by the run's CA does.
//!
//! **The ACL** ([`acl`]) is the same for every role, default deny. For each subject it
//! allows, on the run's keys only: the puts it may send (ingress, checked by the
//! receiver) and receive (egress, checked by the sender), the queries it may send and
//! answer, the replies it may give and receive, and its own liveliness tokens.
//! Declarations (subscribers, queryables, liveliness subscribers and queries) carry no
//! data and are allowed for every authenticated role. Hence: `reward/<i>` leaves the
//! plant towards agent i only; `action/<i>`, `gossip/<i>/*`, `telemetry/<i>` and
//! `state/<i>` replies are accepted from agent i only; `plant`, `reward/*` and
//! `status/plant` from the plant only; `control` queries from the dashboard only.

use std::io::Write;
use std::path::{Path, PathBuf};

use rand::Rng;
use rand::distr::Alphanumeric;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use thiserror::Error;

use crate::Keys;

/// The default log filter of every netmarl process: zenoh at warn, less two warnings a
/// secure run prints per link by design: host names are not verified (identity is the
/// certificate's CN, which the ACL checks on both ends), and "multiple network interfaces"
/// from the ACL (its subjects never name an interface, so every interface matches); and the
/// lossy lane's startup race: a best-effort message on the UDP link can overtake the
/// declaration of its key expression on the TCP link, and zenoh drops it with an ERROR
/// "Route data with unknown scope" (a per-round message lost once, which the round
/// protocol handles as any loss).
pub const DEFAULT_LOG_FILTER: &str = "info,zenoh=warn,zenoh_link_commons::quic::utils=error,zenoh::net::routing::interceptor::access_control=error,zenoh::net::routing::dispatcher::pubsub=off";

/// The CA certificate's file name in a key directory.
pub const CA_FILE: &str = "ca.cert.pem";
/// The manifest's file name in a key directory.
pub const MANIFEST_FILE: &str = "keys.json";
/// The HTTP reader token's file name in a key directory (secret: the readers' only).
pub const HTTP_TOKEN_FILE: &str = "http.token";
/// The file of the reader token's SHA-256, hex (every role's, public).
pub const HTTP_DIGEST_FILE: &str = "http.sha256";

/// SHA-256 of an HTTP reader token: what a role compares a presented token's digest to.
pub fn token_digest(token: &str) -> [u8; 32] {
    use sha2::Digest;
    sha2::Sha256::digest(token.as_bytes()).into()
}

/// The reader-token digest a role started with `--zenoh-config config` must enforce:
/// `Some` when the config lies in a `netmarl keys` directory (a manifest beside it),
/// read from that directory's [`HTTP_DIGEST_FILE`]; `None` for any other config. A key
/// set without the digest (written before it existed) is an error, not an open server.
pub fn http_digest_for(config: &Path) -> Result<Option<[u8; 32]>, SecureError> {
    let Some(dir) = config.parent() else {
        return Ok(None);
    };
    if !dir.join(MANIFEST_FILE).exists() {
        return Ok(None);
    }
    read_http_digest(dir).map(Some)
}

/// Reads `<dir>/http.sha256` (64 hex digits, surrounding whitespace ignored).
pub fn read_http_digest(dir: &Path) -> Result<[u8; 32], SecureError> {
    let path = dir.join(HTTP_DIGEST_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| {
        if source.kind() == std::io::ErrorKind::NotFound {
            SecureError::Invalid(format!(
                "{} is missing: this key set predates HTTP reader tokens; regenerate it (netmarl keys --force)",
                path.display()
            ))
        } else {
            SecureError::Io {
                path: path.clone(),
                source,
            }
        }
    })?;
    parse_http_digest(text.trim()).ok_or_else(|| {
        SecureError::Invalid(format!(
            "{}: expected the 64 hex digits of a SHA-256",
            path.display()
        ))
    })
}

/// The 32 bytes of a SHA-256 written as 64 hex digits (none: anything else).
pub fn parse_http_digest(hex: &str) -> Option<[u8; 32]> {
    if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, b) in out.iter_mut().enumerate() {
        *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// One process's identity in a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// The plant (env-sim).
    Plant,
    /// Agent i.
    Agent(usize),
    /// The dashboard.
    Dashboard,
}

impl Role {
    /// The certificate common name and zenoh user name: `plant`, `agent-3`, `dashboard`.
    pub fn name(&self) -> String {
        match self {
            Role::Plant => "plant".into(),
            Role::Agent(i) => format!("agent-{i}"),
            Role::Dashboard => "dashboard".into(),
        }
    }

    /// `<dir>/<role>.json5`, the role's zenoh config.
    pub fn config_file(&self, dir: &Path) -> PathBuf {
        dir.join(format!("{}.json5", self.name()))
    }

    /// The files of a key directory this role's process needs (a container mounts these
    /// and nothing else): the CA certificate, the manifest, the reader-token digest, its
    /// certificate, key and config, and its dictionary when one is dialed.
    pub fn files(&self) -> Vec<String> {
        let name = self.name();
        let mut files = vec![
            CA_FILE.to_string(),
            MANIFEST_FILE.to_string(),
            HTTP_DIGEST_FILE.to_string(),
            format!("{name}.cert.pem"),
            format!("{name}.key.pem"),
            format!("{name}.json5"),
        ];
        if *self != Role::Dashboard {
            files.push(format!("{name}.dict"));
        }
        files
    }

    /// Every role of a run of `n` agents.
    pub fn all(n: usize) -> Vec<Role> {
        std::iter::once(Role::Plant)
            .chain((0..n).map(Role::Agent))
            .chain(std::iter::once(Role::Dashboard))
            .collect()
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

/// What [`generate`] is asked for.
#[derive(Clone, Debug)]
pub struct KeyOptions {
    /// Run id (the ACL covers `netmarl/<run>/**` only).
    pub run: String,
    /// Number of agents.
    pub agents: usize,
    /// Directory to write into (created; must not hold a key set unless `force`).
    pub out: PathBuf,
    /// The path under which the processes will see `out` (a container mount such as
    /// `/keys`); default: `out` made absolute.
    pub mount: Option<PathBuf>,
    /// Certificate validity in days from now.
    pub valid_days: u32,
    /// Overwrite an existing key set.
    pub force: bool,
}

/// What a key directory holds (`keys.json`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Manifest {
    /// Run id.
    pub run: String,
    /// Number of agents.
    pub agents: usize,
    /// Role names, in order: plant, agent-0 … agent-(N-1), dashboard.
    pub roles: Vec<String>,
    /// Where the configs expect the directory.
    pub mount: PathBuf,
    /// Certificates expire at this Unix time (seconds).
    pub not_after_unix: i64,
}

/// Why no key set could be written.
#[derive(Debug, Error)]
pub enum SecureError {
    /// Bad request.
    #[error("{0}")]
    Invalid(String),
    /// Certificate generation failed.
    #[error("certificate generation: {0}")]
    Cert(#[from] rcgen::Error),
    /// A file could not be written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        source: std::io::Error,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SecureError + '_ {
    move |source| SecureError::Io {
        path: path.to_owned(),
        source,
    }
}

fn write_file(path: &Path, text: &str, secret: bool) -> Result<(), SecureError> {
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(if secret { 0o600 } else { 0o644 });
    }
    let mut f = opts.open(path).map_err(io(path))?;
    #[cfg(unix)]
    {
        // `mode` applies to new files only; an overwritten one keeps its old bits, so
        // they are set before a byte of the secret is written.
        use std::os::unix::fs::PermissionsExt;
        let mode = if secret { 0o600 } else { 0o644 };
        f.set_permissions(std::fs::Permissions::from_mode(mode))
            .map_err(io(path))?;
    }
    f.write_all(text.as_bytes()).map_err(io(path))?;
    f.sync_all().map_err(io(path))?;
    Ok(())
}

fn password() -> String {
    rand::rng()
        .sample_iter(&Alphanumeric)
        .take(32)
        .map(char::from)
        .collect()
}

/// The roles that may dial `role` (its dictionary): everyone else for the plant and the
/// agents (which side dials is the deployment's choice), nobody for the dashboard (it
/// only dials).
fn dialers(role: Role, n: usize) -> Vec<Role> {
    match role {
        Role::Dashboard => Vec::new(),
        _ => Role::all(n).into_iter().filter(|r| *r != role).collect(),
    }
}

/// Writes a fresh key set for one run (see the module docs). Returns the manifest.
pub fn generate(opts: &KeyOptions) -> Result<Manifest, SecureError> {
    let keys = Keys::new(&opts.run).map_err(|e| SecureError::Invalid(e.to_string()))?;
    check(opts)?;
    let manifest_path = opts.out.join(MANIFEST_FILE);
    if manifest_path.exists() {
        // --force (`check` refused without it): the previous set goes entirely, so a
        // smaller N leaves no old roles behind.
        remove_previous(&opts.out)?;
    }
    std::fs::create_dir_all(&opts.out).map_err(io(&opts.out))?;
    let mount = match &opts.mount {
        Some(m) => m.clone(),
        None => std::fs::canonicalize(&opts.out).map_err(io(&opts.out))?,
    };
    let validity = Validity::days(opts.valid_days);
    let (ca_params, ca_key) = certificate_authority(&opts.out, &opts.run, &validity)?;
    let issuer = rcgen::Issuer::new(ca_params, &ca_key);

    let roles = Role::all(opts.agents);
    let passwords: Vec<String> = roles.iter().map(|_| password()).collect();
    let set = RoleSet {
        out: &opts.out,
        mount: &mount,
        run: &opts.run,
        agents: opts.agents,
        roles: &roles,
        passwords: &passwords,
        acl: acl(&keys, opts.agents),
    };
    for idx in 0..roles.len() {
        set.write_role(idx, &issuer, &validity)?;
    }
    // The HTTP reader token: the readers (Prometheus, operators) get it, the roles only
    // its digest, so a role's files never let it read another role's `/state`.
    let token = password();
    write_file(&opts.out.join(HTTP_TOKEN_FILE), &format!("{token}\n"), true)?;
    write_file(
        &opts.out.join(HTTP_DIGEST_FILE),
        &format!("{}\n", hex(&token_digest(&token))),
        false,
    )?;
    let manifest = Manifest {
        run: opts.run.clone(),
        agents: opts.agents,
        roles: roles.iter().map(Role::name).collect(),
        mount,
        not_after_unix: i64::try_from(validity.not_after.as_secs()).unwrap_or(i64::MAX),
    };
    write_file(
        &manifest_path,
        &serde_json::to_string_pretty(&manifest).expect("json"),
        false,
    )?;
    Ok(manifest)
}

/// The options' bounds, and no key set overwritten without `force`.
fn check(opts: &KeyOptions) -> Result<(), SecureError> {
    if opts.agents == 0 || opts.agents > 1000 {
        return Err(SecureError::Invalid(format!(
            "--agents must be 1-1000, got {}",
            opts.agents
        )));
    }
    if opts.valid_days == 0 {
        return Err(SecureError::Invalid(
            "--valid-days must be at least 1".into(),
        ));
    }
    if opts.out.join(MANIFEST_FILE).exists() && !opts.force {
        return Err(SecureError::Invalid(format!(
            "{} already holds a key set; pass --force to replace it",
            opts.out.display()
        )));
    }
    Ok(())
}

/// Removes the files of a previous key set from `dir` (nothing else in it).
fn remove_previous(dir: &Path) -> Result<(), SecureError> {
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let path = entry.map_err(io(dir))?.path();
        let name = path.file_name().and_then(|f| f.to_str()).unwrap_or("");
        let ours = [".cert.pem", ".key.pem", ".dict", ".json5"]
            .iter()
            .any(|x| name.ends_with(x))
            || name == MANIFEST_FILE
            || name == HTTP_TOKEN_FILE
            || name == HTTP_DIGEST_FILE;
        if ours {
            std::fs::remove_file(&path).map_err(io(&path))?;
        }
    }
    Ok(())
}

/// When the run's certificates are valid, as times since the Unix epoch.
struct Validity {
    not_before: std::time::Duration,
    not_after: std::time::Duration,
}

impl Validity {
    /// From a day ago (slack for clocks behind ours) to `days` from now.
    fn days(days: u32) -> Self {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let day = std::time::Duration::from_secs(86_400);
        Self {
            not_before: now.saturating_sub(day),
            not_after: now + day * days,
        }
    }

    /// Sets `params`' validity to this one.
    fn apply(&self, params: &mut rcgen::CertificateParams) {
        let epoch = rcgen::date_time_ymd(1970, 1, 1);
        params.not_before = epoch + self.not_before;
        params.not_after = epoch + self.not_after;
    }
}

/// The run's CA: writes its certificate to `out`'s CA file and returns its parameters
/// and key, which sign the roles' certificates (the key is never written).
fn certificate_authority(
    out: &Path,
    run: &str,
    validity: &Validity,
) -> Result<(rcgen::CertificateParams, rcgen::KeyPair), SecureError> {
    let ca_key = rcgen::KeyPair::generate()?;
    let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new())?;
    ca_params.distinguished_name = rcgen::DistinguishedName::new();
    ca_params
        .distinguished_name
        .push(rcgen::DnType::CommonName, format!("netmarl run {run} CA"));
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Constrained(0));
    ca_params.key_usages = vec![
        rcgen::KeyUsagePurpose::KeyCertSign,
        rcgen::KeyUsagePurpose::CrlSign,
    ];
    validity.apply(&mut ca_params);
    let ca_cert = ca_params.self_signed(&ca_key)?;
    write_file(&out.join(CA_FILE), &ca_cert.pem(), false)?;
    Ok((ca_params, ca_key))
}

/// One run's roles and what their files hold in common.
struct RoleSet<'a> {
    out: &'a Path,
    mount: &'a Path,
    run: &'a str,
    agents: usize,
    roles: &'a [Role],
    passwords: &'a [String],
    acl: serde_json::Value,
}

impl RoleSet<'_> {
    /// Writes role `idx`'s certificate and key (signed by `issuer`), the dictionary of
    /// those who may dial it, and its zenoh config (TLS, user/password, the ACL).
    fn write_role(
        &self,
        idx: usize,
        issuer: &rcgen::Issuer<'_, &rcgen::KeyPair>,
        validity: &Validity,
    ) -> Result<(), SecureError> {
        let role = self.roles[idx];
        let name = role.name();
        let key = rcgen::KeyPair::generate()?;
        let mut params = rcgen::CertificateParams::new(vec![name.clone(), "localhost".into()])?;
        params
            .subject_alt_names
            .push(rcgen::SanType::IpAddress([127, 0, 0, 1].into()));
        params.distinguished_name = rcgen::DistinguishedName::new();
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, name.clone());
        // ECDSA keys (rcgen's default, P-256) sign; they never encipher.
        params.key_usages = vec![rcgen::KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![
            rcgen::ExtendedKeyUsagePurpose::ServerAuth,
            rcgen::ExtendedKeyUsagePurpose::ClientAuth,
        ];
        validity.apply(&mut params);
        let cert = params.signed_by(&key, issuer)?;
        let cert_file = format!("{name}.cert.pem");
        let key_file = format!("{name}.key.pem");
        write_file(&self.out.join(&cert_file), &cert.pem(), false)?;
        write_file(&self.out.join(&key_file), &key.serialize_pem(), true)?;
        let dict_file = format!("{name}.dict");
        let dictionary = self.dictionary(role);
        if let Some(text) = &dictionary {
            write_file(&self.out.join(&dict_file), text, true)?;
        }
        let at = |f: &str| self.mount.join(f).display().to_string();
        let mut usrpwd = json!({ "user": name, "password": self.passwords[idx] });
        if dictionary.is_some() {
            usrpwd["dictionary_file"] = json!(at(&dict_file));
        }
        let config = json!({
            "transport": {
                "link": {
                    "tls": {
                        "root_ca_certificate": at(CA_FILE),
                        "listen_certificate": at(&cert_file),
                        "listen_private_key": at(&key_file),
                        "connect_certificate": at(&cert_file),
                        "connect_private_key": at(&key_file),
                        "enable_mtls": true,
                        // Identity is the certificate's CN, checked by the ACL on both
                        // ends; host names (compose service names, loopback) are not.
                        "verify_name_on_connect": false,
                    }
                },
                "auth": { "usrpwd": usrpwd },
            },
            "access_control": self.acl,
        });
        let text = format!(
            "// netmarl run `{}`, role {name}: generated by `netmarl keys`; secret (mode 0600).\n{}\n",
            self.run,
            serde_json::to_string_pretty(&config).expect("json")
        );
        write_file(&role.config_file(self.out), &text, true)
    }

    /// The user:password lines of the roles that may dial `role` (none: nobody dials it).
    fn dictionary(&self, role: Role) -> Option<String> {
        let dial = dialers(role, self.agents);
        if dial.is_empty() {
            return None;
        }
        let mut text = String::new();
        for d in &dial {
            let j = self
                .roles
                .iter()
                .position(|r| r == d)
                .expect("a role of the run");
            text.push_str(&format!("{}:{}\n", d.name(), self.passwords[j]));
        }
        Some(text)
    }
}
/// What one subject may do, as key expressions relative to the run prefix.
struct Grants {
    /// Puts it may send (accepted from it on ingress).
    sends: Vec<String>,
    /// Puts it may receive (sent to it on egress).
    receives: Vec<String>,
    /// Queries it may send (ingress) and replies it may receive (egress).
    queries: Vec<String>,
    /// Queries it answers (egress to it).
    answers: Vec<String>,
    /// Replies it may give (ingress from it).
    replies: Vec<String>,
    /// Its liveliness tokens (ingress from it).
    tokens: Vec<String>,
}

fn grants(role: Role) -> Grants {
    let v = |xs: &[&str]| xs.iter().map(|s| (*s).to_owned()).collect::<Vec<_>>();
    match role {
        Role::Plant => Grants {
            sends: v(&["plant", "reward/*", "status/plant"]),
            receives: v(&["action/*"]),
            queries: Vec::new(),
            answers: v(&["spec", "control"]),
            replies: v(&["spec", "control"]),
            tokens: v(&["alive/plant"]),
        },
        Role::Agent(i) => Grants {
            sends: vec![
                format!("action/{i}"),
                format!("gossip/{i}/*"),
                format!("telemetry/{i}"),
            ],
            receives: vec![
                "plant".into(),
                format!("reward/{i}"),
                format!("gossip/*/{i}"),
            ],
            queries: v(&["spec"]),
            answers: v(&["state/*"]),
            replies: vec![format!("state/{i}")],
            tokens: vec![format!("alive/agent/{i}"), format!("ready/agent/{i}")],
        },
        Role::Dashboard => Grants {
            sends: Vec::new(),
            receives: v(&["status/plant", "telemetry/*"]),
            queries: v(&["spec", "state/*", "control"]),
            answers: Vec::new(),
            replies: Vec::new(),
            tokens: Vec::new(),
        },
    }
}

/// The run's access-control block (zenoh's `access_control`), the same for every role.
pub fn acl(keys: &Keys, n: usize) -> Value {
    let p = keys.prefix();
    let full = |ks: &[String]| ks.iter().map(|k| format!("{p}/{k}")).collect::<Vec<_>>();
    let mut rules = vec![
        json!({
            "id": "declarations",
            "messages": ["declare_subscriber", "declare_queryable",
                         "declare_liveliness_subscriber", "liveliness_query"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [format!("{p}/**")],
        }),
        json!({
            "id": "presence-out",
            "messages": ["liveliness_token"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [format!("{p}/alive/**"), format!("{p}/ready/**")],
        }),
    ];
    let roles = Role::all(n);
    let mut subjects = vec![json!({
        "id": "everyone",
        "cert_common_names": roles.iter().map(Role::name).collect::<Vec<_>>(),
    })];
    let mut policies = vec![json!({
        "id": "everyone",
        "rules": ["declarations", "presence-out"],
        "subjects": ["everyone"],
    })];
    for role in roles {
        let name = role.name();
        let g = grants(role);
        let mut ids = Vec::new();
        let mut rule = |what: &str, message: &str, flow: &str, ks: &[String]| {
            if ks.is_empty() {
                return;
            }
            let id = format!("{name}-{what}");
            rules.push(json!({
                "id": id,
                "messages": [message],
                "flows": [flow],
                "permission": "allow",
                "key_exprs": full(ks),
            }));
            ids.push(id);
        };
        rule("sends", "put", "ingress", &g.sends);
        rule("receives", "put", "egress", &g.receives);
        rule("queries", "query", "ingress", &g.queries);
        rule("gets-replies", "reply", "egress", &g.queries);
        rule("answers", "query", "egress", &g.answers);
        rule("replies", "reply", "ingress", &g.replies);
        rule("tokens", "liveliness_token", "ingress", &g.tokens);
        subjects.push(json!({ "id": name, "cert_common_names": [name] }));
        policies.push(json!({ "id": name, "rules": ids, "subjects": [name] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_key_set_loads_as_zenoh_configs_with_secrets_private() {
        let dir = tempfile::tempdir().unwrap();
        let opts = KeyOptions {
            run: "t".into(),
            agents: 3,
            out: dir.path().join("keys"),
            mount: None,
            valid_days: 30,
            force: false,
        };
        let m = generate(&opts).unwrap();
        assert_eq!(
            m.roles,
            ["plant", "agent-0", "agent-1", "agent-2", "dashboard"]
        );
        for role in Role::all(3) {
            let path = role.config_file(&opts.out);
            let c = zenoh::Config::from_file(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let text = format!("{c}");
            assert!(text.contains("\"deny\""), "{text}");
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
                assert_eq!(mode, 0o600, "{}", path.display());
                let key = opts.out.join(format!("{role}.key.pem"));
                let mode = std::fs::metadata(&key).unwrap().permissions().mode() & 0o777;
                assert_eq!(mode, 0o600, "{}", key.display());
            }
        }
        // The plant's dictionary names every other role, each with a distinct password.
        let dict = std::fs::read_to_string(opts.out.join("plant.dict")).unwrap();
        let lines: Vec<&str> = dict.lines().collect();
        assert_eq!(lines.len(), 4, "{dict}");
        let pw: std::collections::BTreeSet<&str> =
            lines.iter().map(|l| l.split_once(':').unwrap().1).collect();
        assert_eq!(pw.len(), 4);
        assert!(!opts.out.join("dashboard.dict").exists());
        // Not overwritten without --force; the manifest says what the set is for.
        assert!(generate(&opts).is_err());
        let smaller = generate(&KeyOptions {
            force: true,
            agents: 2,
            ..opts.clone()
        })
        .unwrap();
        assert_eq!(smaller.agents, 2);
        assert!(
            !opts.out.join("agent-2.json5").exists(),
            "--force leaves no role of the previous set"
        );
        let m2: Manifest =
            serde_json::from_str(&std::fs::read_to_string(opts.out.join(MANIFEST_FILE)).unwrap())
                .unwrap();
        assert_eq!((m2.run.as_str(), m2.agents), ("t", 2));
    }

    #[test]
    fn a_key_set_holds_the_reader_token_its_roles_hold_only_the_digest_of() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("keys");
        generate(&KeyOptions {
            run: "t".into(),
            agents: 2,
            out: out.clone(),
            mount: None,
            valid_days: 1,
            force: false,
        })
        .unwrap();
        let token = std::fs::read_to_string(out.join(HTTP_TOKEN_FILE)).unwrap();
        let token = token.trim();
        assert_eq!(token.len(), 32);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode =
                |f: &str| std::fs::metadata(out.join(f)).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode(HTTP_TOKEN_FILE), 0o600);
            assert_eq!(mode(HTTP_DIGEST_FILE), 0o644);
        }
        // Every role's config leads to the digest of that token, and nothing a role
        // needs is the token itself.
        for role in Role::all(2) {
            let d = http_digest_for(&role.config_file(&out)).unwrap();
            assert_eq!(d, Some(token_digest(token)), "{role}");
            assert_ne!(d, Some(token_digest("wrong")));
            let files = role.files();
            assert!(
                !files.iter().any(|f| f == HTTP_TOKEN_FILE),
                "{role}: {files:?}"
            );
            for f in &files {
                assert!(
                    out.join(f).exists(),
                    "{role} needs {f}, which the set lacks"
                );
            }
            let others = Role::all(2).into_iter().filter(|r| *r != role);
            for other in others {
                let key = format!("{other}.key.pem");
                assert!(!files.contains(&key), "{role} gets {key}");
            }
        }
        // A config outside a key set means no reader token; a key set whose digest is
        // gone (an older set) is refused, not served openly.
        let plain = dir.path().join("plain.json5");
        std::fs::write(&plain, "{}").unwrap();
        assert_eq!(http_digest_for(&plain).unwrap(), None);
        std::fs::remove_file(out.join(HTTP_DIGEST_FILE)).unwrap();
        let e = http_digest_for(&Role::Plant.config_file(&out)).unwrap_err();
        assert!(e.to_string().contains("regenerate"), "{e}");
        std::fs::write(out.join(HTTP_DIGEST_FILE), "abc\n").unwrap();
        let e = http_digest_for(&Role::Plant.config_file(&out)).unwrap_err();
        assert!(e.to_string().contains("64 hex digits"), "{e}");
        // --force removes both files with the rest.
        generate(&KeyOptions {
            run: "t".into(),
            agents: 2,
            out: out.clone(),
            mount: None,
            valid_days: 1,
            force: true,
        })
        .unwrap();
        let again = std::fs::read_to_string(out.join(HTTP_TOKEN_FILE)).unwrap();
        assert_ne!(again.trim(), token, "a fresh set has a fresh token");
    }

    #[test]
    fn the_acl_grants_each_role_only_its_own_keys() {
        let keys = Keys::new("r").unwrap();
        let a = acl(&keys, 2);
        let rule = |id: &str| {
            a["rules"]
                .as_array()
                .unwrap()
                .iter()
                .find(|r| r["id"] == id)
                .unwrap_or_else(|| panic!("no rule {id}"))
                .clone()
        };
        assert_eq!(
            rule("agent-1-receives")["key_exprs"],
            json!([
                "netmarl/r/plant",
                "netmarl/r/reward/1",
                "netmarl/r/gossip/*/1"
            ])
        );
        assert_eq!(rule("agent-0-sends")["flows"], json!(["ingress"]));
        assert_eq!(
            rule("dashboard-queries")["key_exprs"],
            json!(["netmarl/r/spec", "netmarl/r/state/*", "netmarl/r/control"])
        );
        assert!(
            !a["rules"]
                .as_array()
                .unwrap()
                .iter()
                .any(|r| r["id"] == "dashboard-sends"),
            "the dashboard publishes nothing"
        );
        assert_eq!(a["default_permission"], "deny");
    }
}
