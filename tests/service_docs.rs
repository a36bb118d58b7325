//! Runs every `curl` example of the README's service section
//! against the real server with the shipped model, in document order, and checks
//! that each succeeds (HTTP 2xx) and returns the JSON its route promises.

mod common;

use common::{Server, shipped_models, which};

/// The curl commands of the document's `sh` code blocks (a command runs until
/// the next line that starts with `curl` or the end of its block).
fn curl_commands(doc: &str) -> Vec<String> {
    let mut commands = Vec::new();
    let mut in_sh = false;
    for line in doc.lines() {
        if line.starts_with("```") {
            in_sh = line.trim() == "```sh";
            continue;
        }
        if !in_sh {
            continue;
        }
        if line.starts_with("curl ") {
            commands.push(line.to_string());
        } else if let Some(last) = commands.last_mut()
            && !line.starts_with('#')
            && !line.starts_with("grpcurl")
            && !line.starts_with("cargo")
        {
            last.push('\n');
            last.push_str(line);
        }
    }
    commands
}

/// The README's service section: from its `## The prediction service` heading to
/// the next second-level heading.
fn service_section(readme: &str) -> &str {
    let start = readme.find("\n## The prediction service").expect("README has a service section");
    let rest = &readme[start + 1..];
    let end = rest[3..].find("\n## ").map_or(rest.len(), |i| i + 3);
    &rest[..end]
}

#[test]
fn every_curl_example_in_the_service_docs_works_against_the_shipped_model() {
    let Some(curl) = which("curl") else {
        eprintln!("SKIPPED: no curl binary");
        return;
    };
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let commands = curl_commands(service_section(&readme));
    assert!(commands.len() >= 12, "found only {} curl examples", commands.len());
    let server = Server::start(&shipped_models(), &[]);
    let addr = server.http.to_string();
    for command in &commands {
        // -f: fail on HTTP errors; the documented address is replaced by the test server's.
        let command =
            command.replacen("curl -s", &format!("{} -sf", curl.display()), 1).replace("127.0.0.1:8080", &addr);
        let out = std::process::Command::new("sh").args(["-c", &command]).output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "failed: {command}\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
        if !command.contains("/metrics") {
            let json: serde_json::Value =
                serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{command}: {e}: {stdout}"));
            if command.contains("/v1/predict") {
                let p = &json["prediction"];
                assert_eq!(p["times"].as_array().unwrap().len(), 10);
                // The history ends at 0.45: the predicted times are the grid's exact decimals.
                assert!(stdout.contains(r#""times":[0.5,0.55,0.6,0.65,0.7,0.75,0.8,0.85,0.9,0.95]"#), "{stdout}");
                assert_eq!(p["seed"], "1");
                assert_eq!(p["representatives"].as_array().unwrap().len(), 3);
            }
            if command.contains("\"predict\"") {
                assert_eq!(json["prediction"]["summary"][0]["mean"].as_array().unwrap().len(), 20, "{stdout}");
                // 64-bit integers are strings in the protobuf JSON mapping.
                assert_eq!(json["estimate"]["step"], "2");
            }
        } else {
            assert!(stdout.contains("gantrack_requests_total"), "{stdout}");
        }
    }
}
