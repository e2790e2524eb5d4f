//! The HTTP side: `GET /health`, `GET /info`, `POST /act`, one log line per request, bearer
//! tokens on `/act`, and a graceful stop that lets requests in flight finish.

use std::future::Future;
use std::io::Write as _;
use std::net::SocketAddr;
use std::sync::{Arc, mpsc};
use std::time::Instant;

use axum::Router;
use axum::body::{Body, to_bytes};
use axum::extract::{Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use msfm_flow::Solver;
use msfm_train::Deployed;
use serde_json::{Value, json};
use tokio::net::TcpListener;
use tokio::sync::oneshot;

use crate::error::ServeError;
use crate::info::Info;
use crate::planner::{self, Job};
use crate::request::{RequestError, Schema, parse};

/// How the server runs.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// Where to listen (port 0: any free port, printed when bound).
    pub addr: SocketAddr,
    /// When set, `/act` requires `Authorization: Bearer <token>`.
    pub token: Option<String>,
    /// The most observations one request may carry, and the most plans in one batch.
    pub max_batch: usize,
    /// The largest body accepted, in bytes.
    pub max_body: usize,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 8000)),
            token: None,
            max_batch: 256,
            max_body: 1 << 20,
        }
    }
}

struct App {
    info: Value,
    schema: Schema,
    token: Option<String>,
    max_body: usize,
    jobs: mpsc::Sender<Job>,
}

/// Plans in one batch, carried from `/act` to the log line.
#[derive(Clone, Copy)]
struct BatchSize(usize);

/// A bound server, ready to run.
pub struct Server {
    listener: TcpListener,
    router: Router,
    planner: std::thread::JoinHandle<()>,
}

impl Server {
    /// Binds `options.addr` and starts the planner thread for `policy` with `solver`.
    pub async fn bind(
        policy: Deployed,
        solver: Solver,
        source: &str,
        options: &ServeOptions,
    ) -> Result<Self, ServeError> {
        let info = serde_json::to_value(Info::of(&policy, &solver, source, options.max_batch))
            .unwrap_or_default();
        let schema = Schema {
            keys: policy.deployment.observation(),
            uses_previous: policy.deployment.uses_previous(),
            max_batch: options.max_batch,
        };
        let (jobs, queue) = mpsc::channel();
        let max_rows = options.max_batch;
        let planner = std::thread::Builder::new()
            .name("msfm-planner".into())
            .spawn(move || planner::run(policy, solver, queue, max_rows))
            .map_err(|e| ServeError::Io {
                what: "planner thread".into(),
                message: e.to_string(),
            })?;
        let app = Arc::new(App {
            info,
            schema,
            token: options.token.clone(),
            max_body: options.max_body,
            jobs,
        });
        let router = Router::new()
            .route("/health", get(|| async { axum::Json(json!({"status": "ok"})) }))
            .route("/info", get(info_handler))
            .route("/act", post(act))
            .fallback(|| async {
                error(
                    StatusCode::NOT_FOUND,
                    "",
                    "no such endpoint (GET /health, GET /info, POST /act)",
                )
            })
            .layer(middleware::from_fn(log_request))
            .with_state(app);
        let listener = TcpListener::bind(options.addr).await.map_err(|e| ServeError::Io {
            what: format!("--addr {}", options.addr),
            message: e.to_string(),
        })?;
        Ok(Self { listener, router, planner })
    }

    /// Where it listens.
    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        self.listener
            .local_addr()
            .map_err(|e| ServeError::Io { what: "listener".into(), message: e.to_string() })
    }

    /// Serves until `stop` resolves, then finishes the requests in flight and stops the planner.
    pub async fn run(
        self,
        stop: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let Self { listener, router, planner } = self;
        let served = axum::serve(listener, router).with_graceful_shutdown(stop).await;
        // The router held the last job sender: with it gone the planner's queue closes.
        let _ = tokio::task::spawn_blocking(move || planner.join()).await;
        served.map_err(|e| ServeError::Io { what: "server".into(), message: e.to_string() })
    }
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let interrupt = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => {},
        () = terminate => {},
    }
}

fn error(status: StatusCode, field: &str, message: &str) -> Response {
    (status, axum::Json(json!({"error": message, "field": field}))).into_response()
}

fn refused(e: RequestError) -> Response {
    error(StatusCode::from_u16(e.status).unwrap_or(StatusCode::BAD_REQUEST), &e.field, &e.message)
}

async fn info_handler(State(app): State<Arc<App>>) -> Response {
    axum::Json(app.info.clone()).into_response()
}

fn authorized(app: &App, headers: &HeaderMap) -> bool {
    let Some(token) = &app.token else { return true };
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    // Compared in full whatever the first difference, so timing says nothing about the token.
    given.is_some_and(|g| {
        g.len() == token.len()
            && g.bytes().zip(token.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    })
}

async fn act(State(app): State<Arc<App>>, headers: HeaderMap, body: Body) -> Response {
    if !authorized(&app, &headers) {
        return error(
            StatusCode::UNAUTHORIZED,
            "Authorization",
            "POST /act needs Authorization: Bearer <token>",
        );
    }
    let Ok(bytes) = to_bytes(body, app.max_body).await else {
        return error(
            StatusCode::PAYLOAD_TOO_LARGE,
            "",
            &format!("the body exceeds {} bytes (or could not be read)", app.max_body),
        );
    };
    let request = match parse(&bytes, &app.schema) {
        Ok(r) => r,
        Err(e) => return refused(e),
    };
    let (reply, planned) = oneshot::channel();
    if app.jobs.send(Job { rows: request.rows, reply }).is_err() {
        return error(StatusCode::SERVICE_UNAVAILABLE, "", "the planner has stopped");
    }
    let planned = match planned.await {
        Ok(Ok(planned)) => planned,
        Ok(Err(message)) => return error(StatusCode::INTERNAL_SERVER_ERROR, "", &message),
        Err(_) => return error(StatusCode::SERVICE_UNAVAILABLE, "", "the planner has stopped"),
    };
    let planning_ms = 1e3 * planned.planning_seconds;
    let body = if request.batched {
        json!({"plans": planned.plans, "planning_ms": planning_ms, "batch": planned.batch})
    } else {
        let plan = &planned.plans[0];
        json!({"actions": plan.actions, "off_manifold": plan.off_manifold, "seed": plan.seed, "planning_ms": planning_ms,
               "batch": planned.batch})
    };
    let mut response = axum::Json(body).into_response();
    response.extensions_mut().insert(BatchSize(planned.batch));
    response
}

/// One line per request on stderr: method, path, status, latency and the batch it was planned in.
async fn log_request(request: Request, next: Next) -> Response {
    let (method, path) = (request.method().clone(), request.uri().path().to_string());
    let start = Instant::now();
    let response = next.run(request).await;
    let batch = response
        .extensions()
        .get::<BatchSize>()
        .map_or(String::new(), |b| format!(" batch={}", b.0));
    // The request log never takes the server down: a line stderr cannot take is dropped.
    let _ = writeln!(
        std::io::stderr(),
        "{method} {path} {} {:.2}ms{batch}",
        response.status().as_u16(),
        1e3 * start.elapsed().as_secs_f64()
    );
    response
}
