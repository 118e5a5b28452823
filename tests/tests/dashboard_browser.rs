//! The dashboard in a real browser: headless Chromium (Debian's `chromium` and
//! `chromium-driver`), driven over WebDriver by `fantoccini`, loads the page of a real
//! `gyro-server learner` on loopback.
//!
//! - Runs: starts a run with the page's own form, sees it in the runs table, sees the loss chart
//!   gain points while the run trains, and stops it with the Stop button. Then trains a short
//!   run to the end and opens its controller card: the evaluation table, the classical
//!   baselines, the step response drawn from the served policy (`dashboard-controller.png`), and
//!   the Export button's ONNX file (fetched from the page: 200, non-empty, named RUN-ALGO-N).
//! - Sweeps: composes a small sweep (2 algorithms × 2 seeds, a few hundred tiny offline updates)
//!   with the New sweep form, sees a 400 that names the bad entry, starts it, sees it in the
//!   sweeps list, opens it, waits until it has finished and the comparison table's cells are
//!   filled, sees the mean ± std band chart and the overlay of the runs' raw curves draw points,
//!   and saves a screenshot of the sweep page (`dashboard-sweep.png`, beside `dashboard-run.png`,
//!   in `GYRO_SCREENSHOT_DIR`, else `CARGO_TARGET_DIR`, else the workspace's `target/`).
//!
//! Policy when no browser is installed: with `GYRO_REQUIRE_BROWSER=1` (as `.ci/run` sets, after
//! installing both packages) the tests fail; otherwise they print a loud SKIPPED notice and
//! pass, so a developer machine without Chromium can still run `cargo test`. `CHROMEDRIVER` and
//! `CHROMIUM` override where the two programs are looked for (default: on `PATH`). The two tests
//! take turns (one browser and one learner at a time).
//!
//! The page exposes what the tests read as data attributes: each chart's `<canvas>` has
//! `data-points` (points drawn) and `data-draws`; each run row has `data-id`, `data-status` and
//! `data-step`; the controller card `data-id` and `data-state`, its tables `data-rows`; each sweep row `data-id` and `data-status`; the open sweep's pane `data-id` and
//! `data-status`; its comparison table `data-methods` and `data-rows` (methods whose success cell
//! is filled), each row `data-metric` and each cell `data-method`.

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use gyro_test_support::{free_port, learner, temp_dir, workspace_binary, Process, Spawn};

/// `name` as given by the environment variable `var`, or the first of `names` on `PATH`.
fn find_program(var: &str, names: &[&str]) -> Option<PathBuf> {
    if let Some(p) = std::env::var_os(var) {
        return Some(PathBuf::from(p)).filter(|p| p.is_file());
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|dir| names.iter().map(move |n| dir.join(n)))
        .find(|p| p.is_file())
}

/// Starts chromedriver on a free loopback port and waits until it accepts connections.
fn start_chromedriver(driver: &Path) -> (Process, String) {
    let port = free_port();
    let child = Spawn::new(driver).arg(format!("--port={port}")).start();
    let deadline = Instant::now() + Duration::from_secs(20);
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "chromedriver never listened");
        std::thread::sleep(Duration::from_millis(100));
    }
    (child, format!("http://127.0.0.1:{port}"))
}

/// Polls `probe` every 100 ms until it returns `Some`, failing with `what` after `limit`.
async fn eventually<T, F, Fut>(limit: Duration, what: &str, mut probe: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let deadline = Instant::now() + limit;
    loop {
        if let Some(v) = probe().await {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn attr(c: &Client, css: &str, name: &str) -> Option<String> {
    c.find(Locator::Css(css))
        .await
        .ok()?
        .attr(name)
        .await
        .ok()?
}

async fn text(c: &Client, css: &str) -> Option<String> {
    c.find(Locator::Css(css)).await.ok()?.text().await.ok()
}

async fn number(c: &Client, css: &str, name: &str) -> Option<u64> {
    attr(c, css, name).await?.parse().ok()
}

async fn set_field(c: &Client, name: &str, value: &str) {
    set_input(c, &format!("#new-run [name={name}]"), value).await;
}

async fn set_input(c: &Client, css: &str, value: &str) {
    let field = c
        .find(Locator::Css(css))
        .await
        .unwrap_or_else(|e| panic!("the page has `{css}`: {e}"));
    field.clear().await.unwrap();
    field.send_keys(value).await.unwrap();
}

async fn click(c: &Client, css: &str) {
    c.find(Locator::Css(css))
        .await
        .unwrap_or_else(|e| panic!("the page has `{css}`: {e}"))
        .click()
        .await
        .unwrap_or_else(|e| panic!("`{css}` takes a click: {e}"));
}

/// Where screenshots go: `GYRO_SCREENSHOT_DIR`, else `CARGO_TARGET_DIR`, else `target/`.
fn screenshot_dir() -> PathBuf {
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = std::env::var_os("GYRO_SCREENSHOT_DIR")
        .or_else(|| std::env::var_os("CARGO_TARGET_DIR"))
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("target"));
    if dir.is_absolute() {
        dir
    } else {
        workspace.join(dir)
    }
}

async fn screenshot(c: &Client, name: &str) {
    match c.screenshot().await {
        Ok(png) => {
            let dir = screenshot_dir();
            let path = dir.join(name);
            match std::fs::create_dir_all(&dir).and_then(|()| std::fs::write(&path, png)) {
                Ok(()) => eprintln!("screenshot: {}", path.display()),
                Err(e) => eprintln!("screenshot {} not saved: {e}", path.display()),
            }
        }
        Err(e) => eprintln!("no screenshot: {e}"),
    }
}

async fn connected(c: &Client, url: &str) {
    c.goto(url).await.expect("the dashboard loads");
    assert_eq!(c.title().await.unwrap(), "gyro · learner");
    eventually(
        Duration::from_secs(20),
        "the page to reach the API",
        || async {
            let text = c
                .find(Locator::Id("health"))
                .await
                .ok()?
                .text()
                .await
                .ok()?;
            text.starts_with("connected").then_some(())
        },
    )
    .await;
}

async fn drive_run(c: &Client, url: &str) {
    connected(c, url).await;
    let empty = c.find(Locator::Id("no-runs")).await.unwrap();
    assert!(empty.is_displayed().await.unwrap(), "no runs yet");

    // Start a small BC run from the page's form: long enough (50 000 tiny updates) to watch.
    // The algorithm picker is the server's registry.
    eventually(
        Duration::from_secs(20),
        "the algorithm picker to list the registry",
        || async {
            c.find(Locator::Css("#new-run [name=algo] option[value=td3bc]"))
                .await
                .ok()
                .map(|_| ())
        },
    )
    .await;
    c.find(Locator::Css("#new-run [name=algo] option[value=bc]"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    set_field(c, "offline_steps", "50000").await;
    set_field(c, "online_steps", "0").await;
    set_field(
        c,
        "settings",
        "hidden=16x2 batch_size=16 dataset_episodes=20 log_every=10 eval_every=2000 \
         eval_trials=2 final_eval_trials=2",
    )
    .await;
    c.find(Locator::Css("#new-run button[type=submit]"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let id = eventually(Duration::from_secs(20), "the run in the table", || async {
        attr(c, "#runs tr[data-id]", "data-id").await
    })
    .await;
    let msg = c.find(Locator::Id("new-run-msg")).await.unwrap();
    assert_eq!(msg.text().await.unwrap(), format!("started {id}"));
    let row = format!("#runs tr[data-id='{id}']");
    // The table re-renders every refresh, so an element found a moment ago may be stale:
    // every read finds its element afresh and retries.
    let cells = eventually(Duration::from_secs(20), "the run's row text", || async {
        text(c, &row).await
    })
    .await;
    assert!(
        cells.contains("bc") && cells.contains("fl-noisy"),
        "{cells}"
    );
    eventually(
        Duration::from_secs(20),
        "the empty-table note to go",
        || async {
            let note = c.find(Locator::Id("no-runs")).await.ok()?;
            (!note.is_displayed().await.ok()?).then_some(())
        },
    )
    .await;

    // The loss chart fills while the run trains (Server-Sent Events → canvas).
    let first = eventually(Duration::from_secs(60), "loss points", || async {
        number(c, "#c-loss", "data-points").await.filter(|&n| n > 0)
    })
    .await;
    let later = eventually(Duration::from_secs(60), "more loss points", || async {
        number(c, "#c-loss", "data-points")
            .await
            .filter(|&n| n > first)
    })
    .await;
    let status = attr(c, &row, "data-status").await;
    eprintln!("loss chart: {first} → {later} points; run {id} {status:?}");
    // The table's periodic refresh shows the run's progress advancing.
    let step0 = number(c, &row, "data-step").await.unwrap_or(0);
    eventually(
        Duration::from_secs(30),
        "the run's step to advance",
        || async {
            number(c, &row, "data-step")
                .await
                .filter(|&s| s > step0)
                .map(|_| ())
        },
    )
    .await;

    screenshot(c, "dashboard-run.png").await;

    // Stop it from the page.
    c.find(Locator::Id("stop"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let end = eventually(Duration::from_secs(30), "the run to stop", || async {
        attr(c, &row, "data-status")
            .await
            .filter(|s| s == "stopped" || s == "finished")
    })
    .await;
    assert_eq!(end, "stopped", "stopped before its 50 000 updates");

    drive_controller_card(c).await;
}

/// A short run trained to the end from the form, then its controller card: the evaluation
/// table, the classical baselines, the step response drawn from the served policy, and the
/// Export button's file.
async fn drive_controller_card(c: &Client) {
    set_field(c, "offline_steps", "300").await;
    set_field(
        c,
        "settings",
        "hidden=16x2 batch_size=16 dataset_episodes=20 log_every=10 eval_every=100 \
         eval_trials=2 final_eval_trials=4",
    )
    .await;
    let before = text(c, "#new-run-msg").await.unwrap_or_default();
    click(c, "#new-run button[type=submit]").await;
    let id = eventually(
        Duration::from_secs(20),
        "the second run to start",
        || async {
            text(c, "#new-run-msg")
                .await
                .filter(|m| *m != before)
                .and_then(|m| m.strip_prefix("started ").map(str::to_string))
        },
    )
    .await;
    let row = format!("#runs tr[data-id='{id}']");
    eventually(
        Duration::from_secs(120),
        "the second run to finish",
        || async {
            let status = attr(c, &row, "data-status").await?;
            assert!(status != "failed" && status != "stopped", "{id} {status}");
            (status == "finished").then_some(())
        },
    )
    .await;
    click(c, &row).await;
    eventually(Duration::from_secs(30), "the controller card", || async {
        let card = c.find(Locator::Id("controller")).await.ok()?;
        let shown = card.is_displayed().await.ok()?;
        let state = card.attr("data-state").await.ok()??;
        assert_ne!(state, "error", "{:?}", text(c, "#ctl-msg").await);
        (shown && card.attr("data-id").await.ok()?? == id && state == "ready").then_some(())
    })
    .await;
    let rows = number(c, "#ctl-eval", "data-rows").await.unwrap_or(0);
    assert!(rows >= 5, "evaluation rows: {rows}");
    let title = text(c, "#ctl-title").await.unwrap_or_default();
    assert!(
        title.contains("checkpoint") && title.contains("updates"),
        "{title}"
    );
    let baselines = number(c, "#ctl-baselines", "data-rows").await.unwrap_or(0);
    assert_eq!(baselines, 3, "fl, pid and fl-i");
    let points = eventually(Duration::from_secs(10), "step-response points", || async {
        number(c, "#c-step", "data-points").await.filter(|&n| n > 0)
    })
    .await;
    assert_eq!(
        points,
        2 * 441,
        "θ and φ over the step scenario's 441 samples"
    );
    // The Export button's file: fetched from the page, as the browser downloads it.
    let href = attr(c, "#ctl-export", "href")
        .await
        .expect("an export link");
    assert!(href.contains(&format!("/api/runs/{id}/export")), "{href}");
    let file = c
        .execute(
            "return fetch(arguments[0]).then(async (r) => ({status: r.status, \
             type: r.headers.get('content-type'), disposition: r.headers.get('content-disposition'), \
             size: (await r.arrayBuffer()).byteLength}));",
            vec![serde_json::json!(href)],
        )
        .await
        .expect("the export from the page's origin");
    assert_eq!(file["status"], 200, "{file}");
    assert_eq!(file["type"], "application/octet-stream", "{file}");
    assert!(file["size"].as_u64().unwrap_or(0) > 1000, "{file}");
    let disposition = file["disposition"].as_str().unwrap_or_default();
    assert!(
        disposition.contains(&format!("{id}-bc-")) && disposition.ends_with(".onnx\""),
        "{disposition}"
    );
    eprintln!("controller card of {id}: {rows} evaluation rows, {points} step points, {file}");
    c.set_window_size(1440, 2000).await.unwrap();
    tokio::time::sleep(Duration::from_millis(600)).await;
    screenshot(c, "dashboard-controller.png").await;
}

async fn drive_sweep(c: &Client, url: &str) {
    connected(c, url).await;
    click(c, "#tab-sweeps").await;
    eventually(Duration::from_secs(20), "the empty sweeps list", || async {
        let note = c.find(Locator::Id("no-sweeps")).await.ok()?;
        note.is_displayed().await.ok()?.then_some(())
    })
    .await;

    // Compose 2 algorithms × 2 seeds with the form; the algorithm picker is the registry.
    eventually(
        Duration::from_secs(20),
        "the sweep form's algorithm picker",
        || async {
            c.find(Locator::Css("#sweep-algos input[name=algos][value=trqam]"))
                .await
                .ok()
                .map(|_| ())
        },
    )
    .await;
    for algo in ["bc", "trqam"] {
        let css = format!("#sweep-algos input[name=algos][value={algo}]");
        let checkbox = c.find(Locator::Css(&css)).await.unwrap();
        if !checkbox.is_selected().await.unwrap() {
            checkbox.click().await.unwrap();
        }
    }
    let form = "#new-sweep";
    set_input(c, &format!("{form} [name=name]"), "browser-smoke").await;
    set_input(c, &format!("{form} [name=seeds]"), "0,1").await;
    click(c, &format!("{form} [name=dataset] option[value=fl-noisy]")).await;
    set_input(c, &format!("{form} [name=offline_steps]"), "200").await;
    set_input(c, &format!("{form} [name=online_steps]"), "0").await;
    set_input(
        c,
        &format!("{form} [name=settings]"),
        "dataset_episodes=200 hidden=16x2 eval_every=100 eval_trials=10 final_eval_trials=20 \
         log_every=20",
    )
    .await;
    let trqam_own = "#sweep-algos input.algo-settings[data-algo=trqam]";
    // A setting trqam does not have: the server refuses the sweep, naming the entry.
    set_input(c, trqam_own, "critic_hidden=16x2 no_such_setting=1").await;
    click(c, "#sweep-submit").await;
    let refusal = eventually(Duration::from_secs(20), "the sweep's refusal", || async {
        let class = attr(c, "#new-sweep-msg", "class").await?;
        let msg = text(c, "#new-sweep-msg").await?;
        (class.contains("err") && !msg.is_empty()).then_some(msg)
    })
    .await;
    assert!(
        refusal.starts_with("400") && refusal.contains("no_such_setting"),
        "{refusal}"
    );
    set_input(c, trqam_own, "critic_hidden=16x2 pretrain_steps=50").await;

    // The composed spec, as the textarea shows it and as it is sent.
    let composed = c
        .find(Locator::Id("sweep-json"))
        .await
        .unwrap()
        .prop("value")
        .await
        .unwrap()
        .expect("the spec textarea has a value");
    let spec: serde_json::Value = serde_json::from_str(&composed)
        .unwrap_or_else(|e| panic!("the composed spec is JSON ({e}): {composed}"));
    assert_eq!(spec["name"], "browser-smoke", "{composed}");
    assert_eq!(
        spec["grid"]["seed"],
        serde_json::json!([0, 1]),
        "{composed}"
    );
    assert_eq!(spec["base"]["dataset"], "fl-noisy", "{composed}");
    assert_eq!(spec["base"]["offline_steps"], 200, "{composed}");
    assert_eq!(spec["base"]["settings"]["hidden"], "16x2", "{composed}");
    assert_eq!(
        spec["runs"],
        serde_json::json!([{"algo": "bc"}, {"algo": "trqam",
            "settings": {"critic_hidden": "16x2", "pretrain_steps": 50}}]),
        "{composed}"
    );
    let plan = text(c, "#sweep-plan").await.unwrap_or_default();
    assert!(plan.contains("4 runs"), "{plan}");

    click(c, "#sweep-submit").await;
    let started = eventually(Duration::from_secs(20), "the sweep to start", || async {
        text(c, "#new-sweep-msg")
            .await
            .filter(|m| m.starts_with("started "))
    })
    .await;
    let id = eventually(Duration::from_secs(20), "the sweep in the list", || async {
        attr(c, "#sweeps tr[data-id]", "data-id").await
    })
    .await;
    assert!(
        started.starts_with(&format!("started {id} · 4 runs")),
        "{started}"
    );
    let row = format!("#sweeps tr[data-id='{id}']");
    let cells = eventually(Duration::from_secs(20), "the sweep's row text", || async {
        text(c, &row).await
    })
    .await;
    assert!(cells.contains("browser-smoke"), "{cells}");

    // Open it: the sweep page polls until every run has ended.
    let t0 = Instant::now();
    click(c, &row).await;
    eventually(Duration::from_secs(20), "the sweep page", || async {
        let pane = c.find(Locator::Id("pane-sweep")).await.ok()?;
        let shown = pane.is_displayed().await.ok()?;
        (shown && pane.attr("data-id").await.ok()?? == id).then_some(())
    })
    .await;
    eventually(Duration::from_secs(150), "the sweep to finish", || async {
        let status = attr(c, "#pane-sweep", "data-status").await?;
        assert_ne!(status, "stopped", "the sweep was stopped");
        let filled = number(c, "#sweep-table", "data-rows").await?;
        (status == "finished" && filled == 2).then_some(())
    })
    .await;
    eprintln!(
        "sweep {id} finished {:.1} s after opening it",
        t0.elapsed().as_secs_f64()
    );
    let mut success = vec![];
    for cell in c
        .find_all(Locator::Css(
            "#sweep-table tr[data-metric^=success] td[data-method]",
        ))
        .await
        .unwrap()
    {
        success.push((
            cell.attr("data-method").await.unwrap().unwrap_or_default(),
            cell.text().await.unwrap(),
        ));
    }
    eprintln!("success cells: {success:?}");
    assert_eq!(success.len(), 2, "{success:?}");
    for (method, cell) in &success {
        assert!(
            cell != "—" && cell.contains(" ± ") && !cell.contains('('),
            "{method}: {cell}"
        );
    }
    assert!(
        success.iter().any(|(m, _)| m.starts_with("bc")),
        "{success:?}"
    );
    assert!(
        success.iter().any(|(m, _)| m.starts_with("trqam")),
        "{success:?}"
    );
    let statuses = c
        .find_all(Locator::Css("#sweep-runs tr[data-id]"))
        .await
        .unwrap();
    assert_eq!(statuses.len(), 4);
    for r in statuses {
        assert_eq!(
            r.attr("data-status").await.unwrap().as_deref(),
            Some("finished")
        );
    }
    // The table shows the server's printed cells verbatim (the digits of `gyro-server compare`).
    let api = c
        .execute(
            "return fetch('/api/sweeps/' + arguments[0]).then((r) => r.json());",
            vec![serde_json::json!(id)],
        )
        .await
        .expect("the sweep from the page's origin");
    let comparison = &api["comparison"];
    let methods = comparison["methods"].as_array().expect("methods");
    assert_eq!(methods.len(), 2, "{comparison}");
    for row in comparison["rows"].as_array().expect("rows") {
        let metric = row["metric"].as_str().unwrap();
        for (method, cell) in methods.iter().zip(row["cells"].as_array().unwrap()) {
            let label = method["label"].as_str().unwrap();
            let css = format!("#sweep-table tr[data-metric={metric:?}] td[data-method={label:?}]");
            let shown = text(c, &css).await;
            assert_eq!(shown.as_deref(), cell.as_str(), "{metric}, {label}");
        }
    }
    // Mean ± std bands: 2 methods × 2 evaluations (after 100 and 200 updates).
    let band = eventually(Duration::from_secs(10), "band points", || async {
        number(c, "#s-success-updates", "data-points")
            .await
            .filter(|&n| n >= 4)
    })
    .await;

    // Overlay every run's raw curve, then smooth it.
    click(c, "#ov-all").await;
    let overlay = eventually(Duration::from_secs(20), "overlay points", || async {
        number(c, "#s-overlay", "data-points")
            .await
            .filter(|&n| n >= 8)
    })
    .await;
    let draws = number(c, "#s-overlay", "data-draws").await.unwrap_or(0);
    c.execute(
        "const s = document.getElementById('smoothing'); s.value = '0.6'; \
         s.dispatchEvent(new Event('input', {bubbles: true}));",
        vec![],
    )
    .await
    .unwrap();
    eventually(Duration::from_secs(10), "a smoothed redraw", || async {
        number(c, "#s-overlay", "data-draws")
            .await
            .filter(|&n| n > draws)
            .map(|_| ())
    })
    .await;
    eprintln!("success band: {band} points; overlay of 4 runs: {overlay} points");

    // The whole sweep page, for people to look at.
    c.set_window_size(1440, 2200).await.unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    screenshot(c, "dashboard-sweep.png").await;
}

/// One browser and one learner at a time: the tests take turns.
static BROWSER: Mutex<()> = Mutex::new(());

enum Scenario {
    Run,
    Sweep,
}

fn in_headless_chromium(scenario: Scenario) {
    let _turn = BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let required = std::env::var("GYRO_REQUIRE_BROWSER").is_ok_and(|v| v == "1");
    let driver = find_program("CHROMEDRIVER", &["chromedriver"]);
    let browser = find_program(
        "CHROMIUM",
        &["chromium", "chromium-browser", "google-chrome"],
    );
    let (Some(driver), Some(browser)) = (driver, browser) else {
        let message =
            "chromedriver and chromium are needed (apt-get install chromium chromium-driver)";
        assert!(!required, "GYRO_REQUIRE_BROWSER=1 but {message}");
        eprintln!("\n========================================================================");
        eprintln!("SKIPPED dashboard browser test: {message}.");
        eprintln!("Set GYRO_REQUIRE_BROWSER=1 to make this a failure (CI does).");
        eprintln!("========================================================================\n");
        return;
    };
    let data = temp_dir("browser");
    let server = learner(
        workspace_binary("gyro-server", "gyro-server"),
        data.path(),
        &[],
    );
    let http = format!("http://{}", server.http);
    let (_driver, webdriver) = start_chromedriver(&driver);

    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let caps = serde_json::json!({
            "goog:chromeOptions": {
                "binary": browser,
                "args": ["--headless=new", "--no-sandbox", "--disable-gpu",
                         "--disable-dev-shm-usage", "--window-size=1280,1400"],
            }
        });
        let serde_json::Value::Object(caps) = caps else {
            unreachable!()
        };
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        let client = ClientBuilder::new(connector)
            .capabilities(caps)
            .connect(&webdriver)
            .await
            .expect("a WebDriver session in headless Chromium");
        let url = format!("{http}/");
        // The scenario runs as its own task so that the browser is closed even when it fails (a
        // Chromium left running would keep chromedriver's output open, and its reader waiting).
        let c = client.clone();
        let scenario = tokio::spawn(async move {
            let t0 = Instant::now();
            let name = match scenario {
                Scenario::Run => {
                    drive_run(&c, &url).await;
                    "run"
                }
                Scenario::Sweep => {
                    drive_sweep(&c, &url).await;
                    "sweep"
                }
            };
            eprintln!(
                "{name} scenario: {:.1} s in the browser",
                t0.elapsed().as_secs_f64()
            );
        });
        let result = tokio::time::timeout(Duration::from_secs(240), scenario).await;
        let _ = client.close().await;
        match result {
            Err(_) => panic!("the browser test did not finish within 240 s"),
            Ok(Err(e)) if e.is_panic() => std::panic::resume_unwind(e.into_panic()),
            Ok(Err(e)) => panic!("the browser test's task: {e}"),
            Ok(Ok(())) => {}
        }
    });
}

#[test]
fn dashboard_shows_the_run_and_its_chart_updates_in_headless_chromium() {
    in_headless_chromium(Scenario::Run);
}

#[test]
fn dashboard_starts_a_sweep_from_its_form_and_compares_its_runs_in_headless_chromium() {
    in_headless_chromium(Scenario::Sweep);
}
