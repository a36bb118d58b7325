//! Runs every `curl` example of the README's service section
//! against the real server with the shipped model, in document order, and checks
//! that each succeeds (HTTP 2xx) and returns the JSON its route promises.

mod common;

use common::{Server, copy_dir, temp_dir, which};

/// The shipped models the examples name: `lotka-volterra` (the default) and `pedestrian`.
fn example_models() -> std::path::PathBuf {
    let dir = temp_dir("docs-models");
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    for id in ["lotka-volterra", "pedestrian"] {
        assert!(shipped.join(id).join("card.json").is_file(), "models/{id} is not shipped");
        copy_dir(&shipped.join(id), &dir.join(id));
    }
    dir
}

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
    let server = Server::start(&example_models(), &[]);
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
            if command.contains("/v1/predict") && command.contains(r#""model": "pedestrian""#) {
                let p = &json["prediction"];
                assert_eq!(p["model"], "pedestrian", "{stdout}");
                assert_eq!(p["calibrated"], true, "{stdout}");
                // 12 steps of 0.4 s after 2.4, the grid's exact decimals.
                assert!(stdout.contains(r#""times":[2.8,3.2,3.6,4.0,4.4,4.8,5.2,5.6,6.0,6.4,6.8,7.2]"#), "{stdout}");
                let agents: Vec<&str> =
                    p["summary"].as_array().unwrap().iter().map(|a| a["agent_id"].as_str().unwrap()).collect();
                assert_eq!(agents, ["ego", "neighbour_1", "neighbour_2", "neighbour_3", "neighbour_4"]);
                // The ego's mean velocity: 2 components x 12 steps.
                assert_eq!(p["summary"][0]["mean"].as_array().unwrap().len(), 24, "{stdout}");
                assert_eq!(p["representatives"].as_array().unwrap().len(), 3);
            } else if command.contains("/v1/predict") {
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

/// The component schemas of `deploy/openapi.yaml`: schema name -> property name ->
/// the property's text (its line and any more-indented lines below it). The file
/// keeps one layout: schemas at 4 spaces, `properties:` at 6, properties at 8.
fn openapi_schemas(text: &str) -> std::collections::BTreeMap<String, Vec<(String, String)>> {
    let mut schemas = std::collections::BTreeMap::new();
    let start = text.find("\n  schemas:\n").expect("openapi.yaml has components.schemas");
    let mut current: Option<String> = None;
    for line in text[start..].lines().skip(2) {
        let indent = line.len() - line.trim_start().len();
        let trimmed = line.trim();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            continue;
        }
        if indent == 4 {
            let name = trimmed.trim_end_matches(':').to_string();
            schemas.insert(name.clone(), Vec::new());
            current = Some(name);
        } else if indent == 8
            && let Some(name) = &current
            && let Some((property, rest)) = trimmed.split_once(':')
        {
            schemas.get_mut(name).unwrap().push((property.to_string(), rest.to_string()));
        } else if indent > 8
            && let Some(name) = &current
            && let Some(last) = schemas.get_mut(name).unwrap().last_mut()
        {
            last.1.push_str(trimmed);
        }
    }
    schemas
}

/// `deploy/openapi.yaml` describes every message the HTTP routes exchange, with
/// exactly the proto's fields and the JSON types of the protobuf mapping
/// (64-bit integers as strings, repeated fields as arrays, messages by reference).
#[test]
fn the_openapi_schemas_mirror_the_proto_messages() {
    use prost::Message;
    use prost_types::field_descriptor_proto::{Label, Type};
    let fds = prost_types::FileDescriptorSet::decode(gantrack::service::pb::FILE_DESCRIPTOR_SET).unwrap();
    let messages: std::collections::BTreeMap<String, prost_types::DescriptorProto> = fds
        .file
        .iter()
        .filter(|f| f.package() == "gantrack.v1")
        .flat_map(|f| f.message_type.iter().cloned())
        .map(|m| (m.name().to_string(), m))
        .collect();
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/openapi.yaml")).unwrap();
    let schemas = openapi_schemas(&text);
    // The messages of the HTTP routes and everything they contain.
    let mut todo: Vec<String> = [
        "PredictRequest",
        "PredictResponse",
        "OpenSceneRequest",
        "SceneInfo",
        "TrackRequest",
        "TrackResponse",
        "ListScenesResponse",
        "CloseSceneResponse",
        "ListModelsResponse",
        "ModelInfo",
        "ReloadModelsResponse",
        "OpenDetectionSceneRequest",
        "DetectionSceneInfo",
        "PushDetectionsRequest",
        "PushDetectionsResponse",
        "CloseDetectionSceneResponse",
    ]
    .map(String::from)
    .to_vec();
    let mut checked = std::collections::BTreeSet::new();
    while let Some(name) = todo.pop() {
        if !checked.insert(name.clone()) {
            continue;
        }
        let message = &messages[&name];
        let properties = schemas.get(&name).unwrap_or_else(|| panic!("openapi.yaml has no schema {name}"));
        let fields: Vec<&str> = message.field.iter().map(|f| f.name()).collect();
        let names: Vec<&str> = properties.iter().map(|(p, _)| p.as_str()).collect();
        assert_eq!(names, fields, "schema {name}: properties differ from the proto's fields");
        for (field, (_, schema)) in message.field.iter().zip(properties) {
            let repeated = field.label() == Label::Repeated;
            let what = format!("{name}.{}: {schema}", field.name());
            let nested = field.type_name().rsplit('.').next().unwrap_or("").to_string();
            let map = message
                .nested_type
                .iter()
                .any(|m| m.name() == nested && m.options.as_ref().is_some_and(|o| o.map_entry()));
            if map {
                assert!(schema.contains("type: object") && schema.contains("additionalProperties"), "{what}");
                continue;
            }
            if repeated {
                assert!(schema.contains("type: array"), "{what}");
            }
            let expected = match field.r#type() {
                Type::Message => {
                    todo.push(nested.clone());
                    format!("$ref: \"#/components/schemas/{nested}\"")
                }
                Type::Uint64 | Type::Int64 | Type::Fixed64 | Type::Sint64 | Type::Sfixed64 => "type: string".into(),
                Type::Uint32 | Type::Int32 | Type::Sint32 | Type::Fixed32 | Type::Sfixed32 => "type: integer".into(),
                Type::Double | Type::Float => "type: number".into(),
                Type::Bool => "type: boolean".into(),
                Type::String => "type: string".into(),
                other => panic!("{what}: no JSON type for {other:?}"),
            };
            assert!(schema.contains(&expected), "{what} should say {expected}");
        }
    }
    // Every route's error statuses are described, and each of the table's statuses in the overview.
    for status in ["400", "401", "404", "405", "409", "412", "413", "414", "415", "429", "500", "503"] {
        let described = text.contains(&format!(" {status} ")) || text.contains(&format!(" {status}\n"));
        assert!(described, "openapi.yaml does not describe HTTP {status}");
    }
}
