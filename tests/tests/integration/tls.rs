//! TLS and mutual TLS between real learner and actor processes, with certificates made by rcgen for the test.

use std::path::{Path, PathBuf};
use std::time::Duration;

use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, DistinguishedName, DnType, IsCa, KeyPair};
use tonic::Code;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_tests::{
    LearnerProcess, gradient_push, run, runtime, small_run_config, start_actor, stderr, stdout, wait_with_timeout,
};

/// PEM files of a test CA, a learner certificate for 127.0.0.1 and localhost, and a client certificate.
struct Pki {
    ca: PathBuf,
    server_cert: PathBuf,
    server_key: PathBuf,
    client_cert: PathBuf,
    client_key: PathBuf,
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// A client certificate signed by `ca` whose subject is `CN=<name>`.
fn client_certificate(ca: &CertifiedIssuer<'_, KeyPair>, name: &str) -> (String, String) {
    let key = KeyPair::generate().unwrap();
    let mut params = CertificateParams::new(vec![name.to_owned()]).unwrap();
    params.distinguished_name = DistinguishedName::new();
    params.distinguished_name.push(DnType::CommonName, name);
    (params.signed_by(&key, ca).unwrap().pem(), key.serialize_pem())
}

fn make_pki(dir: &Path) -> Pki {
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
    let server_key = KeyPair::generate().unwrap();
    let server = CertificateParams::new(vec!["127.0.0.1".to_owned(), "localhost".to_owned()])
        .unwrap()
        .signed_by(&server_key, &ca)
        .unwrap();
    let client_key = KeyPair::generate().unwrap();
    let client = CertificateParams::new(vec!["actor".to_owned()]).unwrap().signed_by(&client_key, &ca).unwrap();
    Pki {
        ca: write(dir, "ca.pem", &ca.pem()),
        server_cert: write(dir, "server.pem", &server.pem()),
        server_key: write(dir, "server.key", &server_key.serialize_pem()),
        client_cert: write(dir, "client.pem", &client.pem()),
        client_key: write(dir, "client.key", &client_key.serialize_pem()),
    }
}

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn actors_train_over_mutual_tls_and_clients_without_a_certificate_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let pki = make_pki(dir.path());
    let config = small_run_config(dir.path());
    let learner = LearnerProcess::start(
        &dir.path().join("run"),
        &[
            "--config",
            &config,
            "--tls-cert",
            s(&pki.server_cert),
            "--tls-key",
            s(&pki.server_key),
            "--tls-client-ca",
            s(&pki.ca),
        ],
    );
    let https = format!("https://{}", learner.address);
    let tls = ["--tls-ca", s(&pki.ca), "--tls-cert", s(&pki.client_cert), "--tls-key", s(&pki.client_key)];

    let mut args = tls.to_vec();
    args.extend(["--max-pushes", "3"]);
    let mut actor = start_actor(&https, &args);
    let status = wait_with_timeout(&mut actor, Duration::from_secs(60)).expect("the TLS actor finishes its pushes");
    assert!(status.success(), "{}", learner.log_text());

    // The health probe speaks TLS too.
    let mut health_args = vec!["health", "--address", &https];
    health_args.extend(tls);
    let health = run("learner", &health_args);
    assert!(health.status.success(), "{}", stderr(&health));
    assert_eq!(stdout(&health).trim(), "SERVING");

    // Without a client certificate, or in plain text, nothing gets through.
    let no_cert = run("learner", &["health", "--address", &https, "--tls-ca", s(&pki.ca)]);
    assert!(!no_cert.status.success(), "a client without a certificate was let in: {}", stdout(&no_cert));
    let plain = run("learner", &["health", "--address", &learner.uri()]);
    assert!(!plain.status.success(), "plain HTTP/2 was let in: {}", stdout(&plain));
    // A CA that did not sign the learner's certificate does not verify it.
    let other = make_pki(&{
        let other = dir.path().join("other");
        std::fs::create_dir_all(&other).unwrap();
        other
    });
    let wrong_ca = run("learner", &["health", "--address", &https, "--tls-ca", s(&other.ca)]);
    assert!(!wrong_ca.status.success(), "{}", stdout(&wrong_ca));
}

#[test]
fn actors_train_through_a_relay_over_mutual_tls_at_both_hops() {
    let dir = tempfile::tempdir().unwrap();
    let pki = make_pki(dir.path());
    let config = small_run_config(dir.path());
    let serve_tls = ["--tls-cert", s(&pki.server_cert), "--tls-key", s(&pki.server_key), "--tls-client-ca", s(&pki.ca)];
    let learner =
        LearnerProcess::start(&dir.path().join("run"), &[&["--config", config.as_str()][..], &serve_tls].concat());
    let client_tls = ["--tls-ca", s(&pki.ca), "--tls-cert", s(&pki.client_cert), "--tls-key", s(&pki.client_key)];
    // The relay is a TLS client of the learner and a TLS server of its actors, both with client certificates.
    let relay_serves = [
        "--serve-tls-cert",
        s(&pki.server_cert),
        "--serve-tls-key",
        s(&pki.server_key),
        "--serve-tls-client-ca",
        s(&pki.ca),
    ];
    let relay = vsn_tests::RelayProcess::start(
        dir.path(),
        &format!("https://{}", learner.address),
        &[&relay_serves[..], &client_tls].concat(),
    );
    let https = format!("https://{}", relay.address);
    let mut actor = start_actor(&https, &[&client_tls[..], &["--max-pushes", "3"]].concat());
    let status = wait_with_timeout(&mut actor, Duration::from_secs(60)).expect("the TLS actor finishes its pushes");
    assert!(status.success(), "{}\n{}", relay.log_text(), learner.log_text());
    // In plain text, or without a client certificate, the relay lets nothing through.
    let plain = run("learner", &["health", "--address", &relay.uri()]);
    assert!(!plain.status.success(), "plain HTTP/2 was let in: {}", stdout(&plain));
    let no_cert = run("learner", &["health", "--address", &https, "--tls-ca", s(&pki.ca)]);
    assert!(!no_cert.status.success(), "a client without a certificate was let in: {}", stdout(&no_cert));
    let text = relay.scrape();
    assert_eq!(vsn_tests::metric(&text, "vsn_relay_gradients_received_total"), Some(3.0), "{text}");
    assert!(vsn_tests::metric(&text, "vsn_relay_sums_sent_total").is_some_and(|sums| sums >= 1.0), "{text}");
}

#[test]
fn a_certificate_without_its_key_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let output = run("actor", &["--learner", "https://127.0.0.1:1", "--tls-cert", "client.pem"]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("--tls-key"), "{}", stderr(&output));
    let missing = dir.path().join("missing.pem");
    let output = run(
        "learner",
        &[
            "serve",
            "--run-dir",
            s(dir.path()),
            "--listen",
            "127.0.0.1:0",
            "--tls-cert",
            s(&missing),
            "--tls-key",
            s(&missing),
        ],
    );
    assert!(!output.status.success());
    assert!(stderr(&output).contains("cannot read") && stderr(&output).contains("missing.pem"), "{}", stderr(&output));
}

#[test]
fn under_mutual_tls_the_push_limit_is_per_certificate_subject_whatever_ids_a_client_rotates() {
    let dir = tempfile::tempdir().unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
    let server_key = KeyPair::generate().unwrap();
    let server = CertificateParams::new(vec!["localhost".to_owned()]).unwrap().signed_by(&server_key, &ca).unwrap();
    let ca_path = write(dir.path(), "ca.pem", &ca.pem());
    let cert = write(dir.path(), "server.pem", &server.pem());
    let key = write(dir.path(), "server.key", &server_key.serialize_pem());
    // One push per 100 s per client, a burst of one; no per-id limit.
    let learner = LearnerProcess::start(
        &dir.path().join("run"),
        &[
            "--tls-cert",
            s(&cert),
            "--tls-key",
            s(&key),
            "--tls-client-ca",
            s(&ca_path),
            "--max-push-rate",
            "0",
            "--max-host-push-rate",
            "0.01",
        ],
    );
    let port = learner.address.rsplit(':').next().unwrap().to_owned();
    let pushes_from = |name: &str| {
        let (cert, key) = client_certificate(&ca, name);
        let tls = ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(ca.pem()))
            .identity(Identity::from_pem(cert, key))
            .domain_name("localhost");
        let uri = format!("https://localhost:{port}");
        runtime().block_on(async {
            let channel = Endpoint::from_shared(uri).unwrap().tls_config(tls).unwrap().connect().await.unwrap();
            let mut client = LearnerClient::new(channel);
            let mut refusals = Vec::new();
            for n in 0..4 {
                // An empty gradient: refused for its length once past the rate limit.
                let push = gradient_push(&format!("{name}-{n}"), 0, Vec::new());
                refusals.push(client.push_gradients(push).await.unwrap_err());
            }
            refusals
        })
    };
    // Both clients come from 127.0.0.1: keyed on the address, the second would get nothing through.
    for name in ["actor-a", "actor-b"] {
        let refusals = pushes_from(name);
        let over: Vec<&tonic::Status> = refusals.iter().filter(|s| s.code() == Code::ResourceExhausted).collect();
        assert_eq!(over.len(), 3, "{name}: one push past its own limit, whatever its ids: {refusals:?}");
        let named = format!("certificate subject \"CN={name}\"");
        assert!(over[0].message().contains(&named), "{name}: {:?}", over[0]);
    }
    // A certificate with an empty subject is told apart by its alternative names, and the learner says so.
    let key = KeyPair::generate().unwrap();
    let mut params = CertificateParams::new(vec!["actor-host-7".to_owned()]).unwrap();
    params.distinguished_name = DistinguishedName::new();
    let (cert, key) = (params.signed_by(&key, &ca).unwrap().pem(), key.serialize_pem());
    let tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(ca.pem()))
        .identity(Identity::from_pem(cert, key))
        .domain_name("localhost");
    let refusals: Vec<tonic::Status> = runtime().block_on(async {
        let uri = format!("https://localhost:{port}");
        let channel = Endpoint::from_shared(uri).unwrap().tls_config(tls).unwrap().connect().await.unwrap();
        let mut client = LearnerClient::new(channel);
        let mut refusals = Vec::new();
        for n in 0..2 {
            refusals.push(
                client.push_gradients(gradient_push(&format!("anonymous-{n}"), 0, Vec::new())).await.unwrap_err(),
            );
        }
        refusals
    });
    assert!(refusals[1].message().contains("certificate names \"DNSName(actor-host-7)\""), "{:?}", refusals[1]);
    assert!(learner.log_text().contains("a client certificate has an empty subject"), "{}", learner.log_text());
}
