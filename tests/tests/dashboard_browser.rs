//! The dashboard in a real browser: headless Chromium (Debian's `chromium` and
//! `chromium-driver`), driven over WebDriver by `fantoccini`, loads the page of a real
//! `gyro-server learner` on loopback, starts a run with the page's own form, sees it in the runs
//! table, sees the loss chart gain points while the run trains, and stops it with the Stop button.
//!
//! Policy when no browser is installed: with `GYRO_REQUIRE_BROWSER=1` (as `.ci/run` sets, after
//! installing both packages) the test fails; otherwise it prints a loud SKIPPED notice and
//! passes, so a developer machine without Chromium can still run `cargo test`. `CHROMEDRIVER` and
//! `CHROMIUM` override where the two programs are looked for (default: on `PATH`).
//!
//! The page exposes what the test reads as data attributes: each chart's `<canvas>` has
//! `data-points` (points drawn) and `data-draws`; each run row has `data-id`, `data-status` and
//! `data-step`.

use std::net::TcpStream;
use std::path::{Path, PathBuf};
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
    let field = c
        .find(Locator::Css(&format!("#new-run [name={name}]")))
        .await
        .unwrap_or_else(|e| panic!("the form has a `{name}` field: {e}"));
    field.clear().await.unwrap();
    field.send_keys(value).await.unwrap();
}

async fn drive(c: &Client, url: &str) {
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

    if let Ok(png) = c.screenshot().await {
        let path = std::env::temp_dir().join("gyro-dashboard-browser-test.png");
        if std::fs::write(&path, png).is_ok() {
            eprintln!("screenshot: {}", path.display());
        }
    }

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
}

#[test]
fn dashboard_shows_the_run_and_its_chart_updates_in_headless_chromium() {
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
        let result = tokio::time::timeout(
            Duration::from_secs(240),
            drive(&client, &format!("{http}/")),
        )
        .await;
        let _ = client.close().await;
        result.expect("the browser test finished within 240 s");
    });
}
