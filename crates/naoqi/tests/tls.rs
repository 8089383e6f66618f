//! `tcps://`: the client's TLS against a TLS front (rustls, a fresh
//! self-signed certificate) to the fake NAOqi served by libqi.

mod common;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::time::Duration;

use common::{free_port, have_qi, write_frames, Fake};
use mdqn_naoqi::session::{ConnectOptions, Credentials, Session, TlsTrust};
use mdqn_naoqi::{Error, Value};

/// Accepts TLS on a port and relays the plaintext to `backend`; returns the
/// port and the certificate's fingerprint.
fn tls_front(backend: u16) -> (u16, String) {
    let cert =
        rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()]).unwrap();
    let der = cert.cert.der().to_vec();
    let fp = mdqn_naoqi::tls::fingerprint(&der);
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = Arc::new(
        rustls::ServerConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .unwrap()
            .with_no_client_auth()
            .with_single_cert(
                vec![der.into()],
                rustls::pki_types::PrivateKeyDer::Pkcs8(cert.signing_key.serialize_der().into()),
            )
            .unwrap(),
    );
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    std::thread::spawn(move || {
        for tcp in listener.incoming() {
            let Ok(mut tcp) = tcp else { return };
            let config = config.clone();
            std::thread::spawn(move || {
                let mut conn = rustls::ServerConnection::new(config).unwrap();
                while conn.is_handshaking() {
                    if conn.complete_io(&mut tcp).is_err() {
                        return; // a client that refused our certificate
                    }
                }
                tcp.set_read_timeout(Some(Duration::from_millis(2)))
                    .unwrap();
                let mut back = TcpStream::connect(("127.0.0.1", backend)).unwrap();
                back.set_read_timeout(Some(Duration::from_millis(2)))
                    .unwrap();
                let mut tls = rustls::StreamOwned::new(conn, tcp);
                let mut buf = vec![0u8; 1 << 16];
                loop {
                    match tls.read(&mut buf) {
                        Ok(0) => return,
                        Ok(n) => back.write_all(&buf[..n]).unwrap(),
                        Err(e)
                            if matches!(
                                e.kind(),
                                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                            ) => {}
                        Err(_) => return,
                    }
                    match back.read(&mut buf) {
                        Ok(0) => return,
                        Ok(n) => {
                            if tls.write_all(&buf[..n]).and_then(|_| tls.flush()).is_err() {
                                return;
                            }
                        }
                        Err(e)
                            if matches!(
                                e.kind(),
                                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                            ) => {}
                        Err(_) => return,
                    }
                }
            });
        }
    });
    (port, fp)
}

#[test]
fn tls_with_a_pinned_certificate_and_credentials() {
    if !have_qi() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    write_frames(dir.path());
    let fake = Fake::start(dir.path(), free_port(), &[]);
    let (port, fp) = tls_front(fake.port);
    let url = format!("tcps://127.0.0.1:{port}");
    let opts = |tls: TlsTrust| ConnectOptions {
        credentials: Some(Credentials {
            user: "nao".into(),
            token: "secret".into(),
        }),
        timeout: Duration::from_secs(5),
        tls,
    };
    // Pinned (with colons, as tools print fingerprints): calls work.
    let colons: String = fp
        .as_bytes()
        .chunks(2)
        .map(|c| std::str::from_utf8(c).unwrap().to_uppercase())
        .collect::<Vec<_>>()
        .join(":");
    let s = Session::connect_with(
        &url,
        &opts(TlsTrust {
            fingerprint: Some(colons),
            insecure: false,
        }),
    )
    .unwrap();
    assert_eq!(s.peer(), url);
    let f = s.service("Fake").unwrap();
    assert_eq!(
        f.call("add", &[Value::Int32(2), Value::Int32(3)]).unwrap(),
        Value::Int32(5)
    );
    // Signals and a 150 KB depth frame come through TLS too.
    let sub = f.subscribe("touched").unwrap();
    f.call("poke", &[Value::from("tls")]).unwrap();
    assert_eq!(
        sub.events.recv_timeout(Duration::from_secs(5)).unwrap(),
        Value::Tuple(vec![Value::from("tls"), Value::Double(0.5)])
    );
    let video = s.service("ALVideoDevice").unwrap();
    let h = video
        .call(
            "subscribeCamera",
            &[
                Value::from("t"),
                Value::Int32(2),
                Value::Int32(1),
                Value::Int32(17),
                Value::Int32(5),
            ],
        )
        .unwrap();
    let img = video.call("getImageRemote", &[h]).unwrap();
    let frame = mdqn_naoqi::pepper::image_to_frame(&img).unwrap();
    assert_eq!((frame.width, frame.height, frame.bits), (320, 240, 16));

    // Not pinned: refused, and the error shows what to pin.
    match Session::connect_with(&url, &opts(TlsTrust::default())) {
        Err(Error::Peer(_, m)) => assert!(m.contains(&fp) && m.contains("tls_fingerprint"), "{m}"),
        other => panic!("{:?}", other.map(|s| s.peer().to_string())),
    }
    // Another certificate than the pinned one: refused.
    let wrong = TlsTrust {
        fingerprint: Some("00".repeat(32)),
        insecure: false,
    };
    match Session::connect_with(&url, &opts(wrong)) {
        Err(Error::Peer(_, m)) => assert!(m.contains("not the pinned"), "{m}"),
        other => panic!("{:?}", other.map(|s| s.peer().to_string())),
    }
    // Knowingly insecure: accepted.
    let any = TlsTrust {
        fingerprint: None,
        insecure: true,
    };
    assert!(Session::connect_with(&url, &opts(any))
        .unwrap()
        .services()
        .unwrap()
        .contains(&"Fake".to_string()));
}

#[test]
fn urls_name_the_transport_and_default_ports() {
    use mdqn_naoqi::session::Endpoint;
    let e = Endpoint::parse("tcps://pepper.local").unwrap();
    assert_eq!((e.port, e.tls), (9503, true));
    let e = Endpoint::parse("tcp://10.0.0.2").unwrap();
    assert_eq!((e.host.as_str(), e.port, e.tls), ("10.0.0.2", 9559, false));
    assert!(Endpoint::parse("http://pepper")
        .unwrap_err()
        .to_string()
        .contains("unknown scheme"));
    assert!(Endpoint::parse("tcp://pepper:nine").is_err());
    // IPv6 in brackets, with or without a port; unclosed or bare refused.
    let e = Endpoint::parse("tcp://[::1]:9600").unwrap();
    assert_eq!((e.host.as_str(), e.port), ("::1", 9600));
    let e = Endpoint::parse("tcps://[fe80::2]").unwrap();
    assert_eq!((e.host.as_str(), e.port), ("fe80::2", 9503));
    for bad in ["tcp://[::1", "tcp://::1", "tcp://[::1]x"] {
        assert!(Endpoint::parse(bad).is_err(), "{bad} accepted");
    }
    // A password in the URL is refused and never shown.
    let e = Endpoint::parse("tcp://nao:s3cret@pepper:9559")
        .unwrap_err()
        .to_string();
    assert!(
        !e.contains("s3cret") && e.contains("pepper.password"),
        "{e}"
    );
    assert_eq!(
        mdqn_naoqi::session::redact("tcp://nao:s3cret@pepper:9559"),
        "tcp://nao:***@pepper:9559"
    );
}
