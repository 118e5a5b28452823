//! A minimal HTTP/1.1 client for a server under test: one request per fresh connection (hyper),
//! the whole body read, and a Server-Sent Events reader. Async: call it inside a tokio runtime.

use std::io::{Read, Write};
use std::time::Duration;

use http_body_util::{BodyExt, Full};
use hyper::body::Bytes;
use hyper_util::rt::TokioIo;
use serde_json::Value;

/// An answer: status, headers and the body as text.
#[derive(Debug)]
pub struct Reply {
    pub status: u16,
    pub headers: hyper::HeaderMap,
    pub body: String,
}

impl Reply {
    /// The body as JSON; panics with the body when it is not.
    pub fn json(&self) -> Value {
        serde_json::from_str(&self.body)
            .unwrap_or_else(|e| panic!("{e}: status {} body {:?}", self.status, self.body))
    }
}

/// One Server-Sent Event.
#[derive(Debug, Clone)]
pub struct SseEvent {
    /// `event:` (default `message`).
    pub event: String,
    /// `id:`, if any.
    pub id: Option<String>,
    /// The `data:` lines, joined.
    pub data: String,
}

/// A client of the HTTP server at `host` (`127.0.0.1:PORT`).
#[derive(Clone, Debug)]
pub struct Http {
    host: String,
}

impl Http {
    pub fn new(host: &str) -> Http {
        Http {
            host: host.trim_start_matches("http://").to_string(),
        }
    }

    async fn send(
        &self,
        method: &str,
        path: &str,
        headers: &[(&str, &str)],
        body: &[u8],
    ) -> hyper::Response<hyper::body::Incoming> {
        let stream = tokio::net::TcpStream::connect(&self.host)
            .await
            .unwrap_or_else(|e| panic!("cannot connect to {}: {e}", self.host));
        let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
            .await
            .expect("an HTTP/1.1 handshake");
        tokio::spawn(conn);
        let mut request = hyper::Request::builder()
            .method(method)
            .uri(path)
            .header("host", &self.host);
        for (k, v) in headers {
            request = request.header(*k, *v);
        }
        let request = request
            .body(Full::new(Bytes::copy_from_slice(body)))
            .expect("a valid request");
        sender
            .send_request(request)
            .await
            .unwrap_or_else(|e| panic!("{method} {path}: no response: {e}"))
    }

    /// `method path` with `headers` and `body`; the whole answer.
    pub async fn request(
        &self,
        method: &str,
        path: &str,
        headers: &[(&str, &str)],
        body: &[u8],
    ) -> Reply {
        let response = self.send(method, path, headers, body).await;
        let status = response.status().as_u16();
        let headers = response.headers().clone();
        let body = response
            .into_body()
            .collect()
            .await
            .expect("a whole body")
            .to_bytes();
        Reply {
            status,
            headers,
            body: String::from_utf8_lossy(&body).into_owned(),
        }
    }

    pub async fn get(&self, path: &str) -> Reply {
        self.request("GET", path, &[], b"").await
    }

    /// POST `body` as `application/json`, with `Authorization: Bearer TOKEN` when given.
    pub async fn post_json(&self, path: &str, token: Option<&str>, body: &Value) -> Reply {
        self.post(path, token, body.to_string()).await
    }

    /// POST `body` (JSON text, as is) as `application/json`, with `Authorization: Bearer TOKEN`
    /// when given.
    pub async fn post(&self, path: &str, token: Option<&str>, body: impl AsRef<[u8]>) -> Reply {
        let auth = token.map(|t| format!("Bearer {t}"));
        let mut headers = vec![("content-type", "application/json")];
        if let Some(a) = &auth {
            headers.push(("authorization", a));
        }
        self.request("POST", path, &headers, body.as_ref()).await
    }

    /// GETs an event stream and reads its events until the server ends it; panics after
    /// `timeout`. Returns the status and the events (none when the status is not 200).
    pub async fn sse(
        &self,
        path: &str,
        headers: &[(&str, &str)],
        timeout: Duration,
    ) -> (u16, Vec<SseEvent>) {
        let response = self.send("GET", path, headers, b"").await;
        let status = response.status().as_u16();
        if status == 200 {
            assert_eq!(response.headers()["content-type"], "text/event-stream");
        }
        let mut body = response.into_body();
        let mut text = String::new();
        let read = async {
            while let Some(frame) = body.frame().await {
                if let Ok(data) = frame.expect("a frame").into_data() {
                    text.push_str(&String::from_utf8_lossy(&data));
                }
            }
        };
        tokio::time::timeout(timeout, read)
            .await
            .unwrap_or_else(|_| panic!("the event stream {path} did not end within {timeout:?}"));
        (status, parse_sse(&text))
    }
}

/// The events of an event-stream text (comments and keep-alives skipped).
fn parse_sse(text: &str) -> Vec<SseEvent> {
    text.split("\n\n")
        .filter_map(|block| {
            let mut e = SseEvent {
                event: "message".into(),
                id: None,
                data: String::new(),
            };
            let mut any = false;
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("event: ") {
                    e.event = v.to_string();
                    any = true;
                } else if let Some(v) = line.strip_prefix("id: ") {
                    e.id = Some(v.to_string());
                } else if let Some(v) = line.strip_prefix("data: ") {
                    e.data.push_str(v);
                    any = true;
                }
            }
            any.then_some(e)
        })
        .collect()
}

/// Whether `GET /healthz` on `host` answers 200 (blocking, for startup checks).
pub(crate) fn healthz(host: &str) -> bool {
    let Ok(mut s) = std::net::TcpStream::connect(host) else {
        return false;
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(5)));
    if write!(
        s,
        "GET /healthz HTTP/1.1\r\nhost: {host}\r\nconnection: close\r\n\r\n"
    )
    .is_err()
    {
        return false;
    }
    let mut head = String::new();
    let _ = s.read_to_string(&mut head);
    head.starts_with("HTTP/1.1 200")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn event_streams_parse_into_events() {
        let events = parse_sse(
            "event: run\ndata: {\"a\":1}\n\n: keep-alive\n\nid: 3\nevent: metric\ndata: x\n\n",
        );
        assert_eq!(events.len(), 2);
        assert_eq!(
            (events[0].event.as_str(), events[0].id.as_deref()),
            ("run", None)
        );
        assert_eq!(events[1].id.as_deref(), Some("3"));
        assert_eq!(events[1].data, "x");
    }
}
