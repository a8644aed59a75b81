//! The OpenAPI 3.1 document served at `/openapi.json`, built in code: one function per route's
//! operation object (the route table, `routes.rs`, names each route's function and puts it under
//! the route's path), and [`document`] around them with the shared schemas.
//!
//! `api/tests/openapi.rs` requests every documented path and method and checks the answers'
//! status codes and content types against this document, and compares the served bytes with
//! `api/tests/snapshots/openapi.json`.

use anyd_pseudolabel::{COMMANDS, WAYPOINTS};
use anyd_regions::{LAT_LIMIT, LON_LIMIT};
use serde_json::{json, Value};

use super::config::ServeConfig;
use super::page;
use super::regions::MAX_WITHIN_M;
use super::waypoints::MAX_SPEED;

fn problem(description: &str) -> Value {
    json!({
        "description": description,
        "content": { "application/problem+json": { "schema": { "$ref": "#/components/schemas/Problem" } } }
    })
}

fn ok_json(description: &str, schema: Value) -> Value {
    json!({ "description": description, "content": { "application/json": { "schema": schema } } })
}

fn num_param(name: &str, description: &str, required: bool, min: f64, max: f64) -> Value {
    json!({
        "name": name, "in": "query", "required": required, "description": description,
        "schema": { "type": "number", "minimum": min, "maximum": max }
    })
}

/// A bound as a JSON integer: the body schemas spell their limits `90`, where the query
/// parameters ([`num_param`]) spell theirs `90.0` (the snapshot test pins both spellings).
fn whole(limit: f64) -> Value {
    json!(limit as i64)
}

/// A coordinate in a request body: a number within ±`limit` degrees.
fn body_coordinate(limit: f64) -> Value {
    json!({"type": "number", "minimum": whole(-limit), "maximum": whole(limit)})
}

/// `schema` that also takes `null`: the optional fields take null for "not given", as serde's
/// `Option` reads them.
fn or_null(mut schema: Value, ty: &str) -> Value {
    schema["type"] = json!([ty, "null"]);
    schema
}

/// The command names, in branch order.
fn commands() -> Vec<Value> {
    COMMANDS.iter().map(|c| json!(c)).collect()
}

/// `command`: one of the commands, or null.
fn command_or_null() -> Value {
    let mut names = commands();
    names.push(Value::Null);
    json!({"type": ["string", "null"], "enum": names})
}

/// A real 16×12 PNG (sky over grass), base64: the documented examples must be requests that
/// succeed, so that schema-driven testers (`api/tests/schemathesis.rs`) reach the 200 answers
/// and check them against their schemas.
const EXAMPLE_PNG_BASE64: &str = "iVBORw0KGgoAAAANSUhEUgAAABAAAAAMCAIAAADkharWAAAAHklEQVR42mOsWHCHgRTAxEAiGA4aWB7dSBgNJUIAAP7QBCjtktKLAAAAAElFTkSuQmCC";

/// A point in Miami (a city of the embedded default map and of the test fixture map).
const EXAMPLE_LAT: f64 = 25.76;
const EXAMPLE_LON: f64 = -80.19;

/// Where a frame was taken, as the handlers require it: lat and lon (and perhaps a city, used when
/// the point is outside every city), or a region id alone, or a city code alone. `absent` is the
/// schema of a field the alternative leaves out: `{"type": "null"}` in JSON (where null means not
/// given), `false` (no such field) in a form.
fn place_alternatives(absent: Value, number: Value, string: Value) -> Value {
    let only = |required: &[&str], given: &[(&str, &Value)], left_out: &[&str]| {
        let mut properties = serde_json::Map::new();
        for (name, schema) in given {
            properties.insert(name.to_string(), (*schema).clone());
        }
        for name in left_out {
            properties.insert(name.to_string(), absent.clone());
        }
        json!({ "required": required, "properties": properties })
    };
    json!([
        only(
            &["lat", "lon"],
            &[("lat", &number), ("lon", &number)],
            &["region"]
        ),
        only(&["region"], &[("region", &string)], &["lat", "lon", "city"]),
        only(&["city"], &[("city", &string)], &["lat", "lon", "region"]),
    ])
}

/// What the `oneOf` of a frame says, for its description.
const PLACE_RULE: &str = "Give exactly one of: lat and lon (with city optional, used when the point is outside every city), region alone, or city alone.";

/// One frame of a JSON waypoints request.
fn frame(config: &ServeConfig) -> Value {
    let props = json!({
        "image": { "type": "string", "minLength": 1, "format": "byte", "contentEncoding": "base64", "description": format!("JPEG or PNG bytes, base64 (standard alphabet, padded; a data: URL prefix is accepted); at most {} bytes decoded.", config.max_image_bytes) },
        "speed": { "type": "number", "minimum": 0, "maximum": whole(MAX_SPEED), "description": "Ego speed, m/s." },
        "command": command_or_null(),
        "lat": or_null(body_coordinate(LAT_LIMIT), "number"),
        "lon": or_null(body_coordinate(LON_LIMIT), "number"),
        "within_m": { "type": ["number", "null"], "minimum": 0 },
        "region": { "type": ["string", "null"], "description": "Region id (e.g. MIA-1, or a city-level id such as MIA) instead of lat/lon." },
        "city": { "type": ["string", "null"], "description": "City code (e.g. MIA): alone, the city-level region (a frame without GPS); with lat/lon, used when the point is outside every city." }
    });
    // The handlers refuse unknown fields (a typo must not silently drop a setting), and a frame
    // that names no place or two.
    let place = place_alternatives(
        json!({"type": "null"}),
        json!({"type": "number"}),
        json!({"type": "string"}),
    );
    json!({ "type": "object", "required": ["image", "speed"], "additionalProperties": false, "properties": props,
            "oneOf": place, "description": PLACE_RULE })
}

fn example_frame() -> Value {
    json!({ "image": EXAMPLE_PNG_BASE64, "speed": 5.0, "command": "forward", "lat": EXAMPLE_LAT, "lon": EXAMPLE_LON })
}

/// `GET /`
pub(super) fn page(_: &ServeConfig) -> Value {
    json!({
        "summary": "Map page", "operationId": "page",
        "responses": { "200": { "description": "The HTML map page.", "content": { "text/html": { "schema": { "type": "string" } } } } }
    })
}

/// `GET /assets/{file}`
pub(super) fn asset(_: &ServeConfig) -> Value {
    json!({
        "summary": "Map page assets", "operationId": "asset",
        "parameters": [{ "name": "file", "in": "path", "required": true, "example": "app.js", "schema": { "type": "string", "enum": page::asset_names().collect::<Vec<_>>() } }],
        "responses": {
            "200": { "description": "The asset.", "content": { "text/javascript": {"schema": {"type": "string"}}, "text/css": {"schema": {"type": "string"}}, "application/json": {"schema": {"type": "object"}} } },
            "404": problem("No such asset.")
        }
    })
}

/// `GET /healthz`
pub(super) fn healthz(_: &ServeConfig) -> Value {
    json!({
        "summary": "Liveness", "operationId": "healthz",
        "responses": { "200": ok_json("The process answers.", json!({"type": "object", "properties": {"status": {"const": "ok"}}})) }
    })
}

/// `GET /readyz`
pub(super) fn readyz(_: &ServeConfig) -> Value {
    json!({
        "summary": "Readiness: map and models loaded", "operationId": "readyz",
        "responses": {
            "200": ok_json("Map and models are loaded.", json!({"$ref": "#/components/schemas/Readiness"})),
            "503": ok_json("Something is missing; `map.error` / `models.error` say what.", json!({"$ref": "#/components/schemas/Readiness"}))
        }
    })
}

/// `GET /metrics`
pub(super) fn metrics(_: &ServeConfig) -> Value {
    json!({
        "summary": "Prometheus metrics", "operationId": "metrics",
        "responses": { "200": { "description": "Text exposition format 0.0.4.", "content": { "text/plain": { "schema": { "type": "string" } } } } }
    })
}

/// `GET /openapi.json`
pub(super) fn openapi(_: &ServeConfig) -> Value {
    json!({
        "summary": "This document", "operationId": "openapi",
        "responses": { "200": ok_json("OpenAPI 3.1.", json!({"type": "object"})) }
    })
}

/// `GET /v1/region`
pub(super) fn region(_: &ServeConfig) -> Value {
    let within = num_param(
        "within_m",
        "Outside every city, use the nearest city whose extent is within this many metres.",
        false,
        0.0,
        MAX_WITHIN_M,
    );
    let mut lat = num_param("lat", "Latitude, degrees.", true, -LAT_LIMIT, LAT_LIMIT);
    lat["example"] = json!(EXAMPLE_LAT);
    let mut lon = num_param("lon", "Longitude, degrees.", true, -LON_LIMIT, LON_LIMIT);
    lon["example"] = json!(EXAMPLE_LON);
    json!({
        "summary": "Region of a point", "operationId": "region",
        "parameters": [lat, lon, within],
        "responses": {
            "200": ok_json("The point's region.", json!({"$ref": "#/components/schemas/RegionOfPoint"})),
            "400": problem("lat/lon missing, not numbers, NaN or out of range; within_m invalid."),
            "404": problem("The point is outside every city (and none is within within_m)."),
            "503": problem("No region map is loaded.")
        }
    })
}

/// `GET /v1/regions`
pub(super) fn regions(_: &ServeConfig) -> Value {
    json!({
        "summary": "The region map: cities, K, region ids, vocabulary, version", "operationId": "regions",
        "responses": {
            "200": ok_json("The map.", json!({"$ref": "#/components/schemas/RegionMapSummary"})),
            "503": problem("No region map is loaded.")
        }
    })
}

/// `POST /v1/regions/lookup`
pub(super) fn lookup_batch(config: &ServeConfig) -> Value {
    let point = json!({ "type": "object", "required": ["lat", "lon"], "properties": {
        "lat": body_coordinate(LAT_LIMIT), "lon": body_coordinate(LON_LIMIT) } });
    let feature = json!({ "type": "object", "required": ["geometry"], "properties": { "geometry": {
        "type": "object", "required": ["type", "coordinates"], "properties": {
            "type": {"const": "Point"},
            "coordinates": {"type": "array", "minItems": 2, "prefixItems": [body_coordinate(LON_LIMIT), body_coordinate(LAT_LIMIT)]} } } } });
    let body = json!({ "required": true, "content": { "application/json": {
        "schema": { "oneOf": [
            { "type": "array", "maxItems": config.max_lookup_batch, "items": point },
            { "type": "object", "description": "GeoJSON FeatureCollection of Point features (coordinates [lon, lat]).", "required": ["type", "features"],
              "properties": { "type": {"const": "FeatureCollection"}, "features": {"type": "array", "maxItems": config.max_lookup_batch, "items": feature } } }
        ] },
        "examples": {
            "points": { "value": [{"lat": EXAMPLE_LAT, "lon": EXAMPLE_LON}, {"lat": 0.0, "lon": 0.0}] },
            "geojson": { "value": {"type": "FeatureCollection", "features": [
                {"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": [EXAMPLE_LON, EXAMPLE_LAT]}}]} }
        }
    } } });
    json!({
        "summary": "Region of many points, answers in input order", "operationId": "lookupBatch",
        "parameters": [ num_param("within_m", "As for /v1/region.", false, 0.0, MAX_WITHIN_M) ],
        "requestBody": body,
        "responses": {
            "200": ok_json("One result per point; null outside every city.", json!({"type": "object", "required": ["map_version", "count", "results"], "properties": {
                "map_version": {"type": "string"}, "count": {"type": "integer"},
                "results": {"type": "array", "items": {"oneOf": [{"$ref": "#/components/schemas/RegionAnswer"}, {"type": "null"}]}} }})),
            "400": problem("Body is not JSON, or a point's coordinates are out of range."),
            "413": problem(&format!("More than {} points, or a body over {} bytes.", config.max_lookup_batch, config.max_body_bytes)),
            "415": problem("Content-Type is not application/json."),
            "422": problem("The body has the wrong shape; the title names the element."),
            "503": problem("No region map is loaded.")
        }
    })
}

/// `GET /v1/regions/{city}.geojson`
pub(super) fn city_geojson(_: &ServeConfig) -> Value {
    json!({
        "summary": "A city's region cells and centroids, GeoJSON (RFC 7946)", "operationId": "cityGeojson",
        "parameters": [
            { "name": "city", "in": "path", "required": true, "description": "City code, e.g. MIA.", "example": "MIA", "schema": { "type": "string" } },
            { "name": "traces", "in": "query", "required": false, "description": "Also the configured trace points of the city, one MultiPoint per region (kind traces, sampled).", "schema": { "type": "boolean" } }
        ],
        "responses": {
            "200": { "description": "FeatureCollection: one Polygon per region cell and one Point per centroid; properties region, region_index, city; with traces=true, a MultiPoint of trace points per region.", "content": { "application/geo+json": { "schema": { "type": "object" } } } },
            "400": problem("traces is not true or false."),
            "404": problem("Unknown city code."),
            "503": problem("No region map is loaded.")
        }
    })
}

/// `POST /v1/waypoints`
pub(super) fn waypoints(config: &ServeConfig) -> Value {
    let form = json!({ "type": "object", "required": ["image", "speed"], "additionalProperties": false, "properties": {
        "image": {"type": "string", "minLength": 1, "contentMediaType": "application/octet-stream", "description": "The JPEG or PNG file."},
        "speed": {"type": "number", "minimum": 0, "maximum": whole(MAX_SPEED)}, "command": {"type": "string", "enum": commands()},
        "lat": body_coordinate(LAT_LIMIT), "lon": body_coordinate(LON_LIMIT),
        "within_m": {"type": "number", "minimum": 0}, "region": {"type": "string", "maxLength": 256},
        "city": {"type": "string", "maxLength": 256} },
        "oneOf": place_alternatives(json!(false), json!({}), json!({})), "description": PLACE_RULE });
    json!({
        "summary": "Predict waypoints for one frame", "operationId": "waypoints",
        "requestBody": { "required": true, "content": {
            "application/json": { "schema": frame(config), "example": example_frame() },
            "multipart/form-data": { "schema": form }
        } },
        "responses": {
            "200": ok_json("Ensemble statistics per command branch.", json!({"$ref": "#/components/schemas/Prediction"})),
            "400": problem("Body is not JSON / not readable multipart; coordinates out of range."),
            "413": problem(&format!("Image over {} bytes or {} pixels, or body over {} bytes.", config.max_image_bytes, config.max_decoding_pixels.min(config.max_pixels_per_request), config.max_body_bytes)),
            "415": problem("Content-Type is neither application/json nor multipart/form-data."),
            "422": problem("A field is missing or invalid: image not a JPEG/PNG, unknown region id, point outside every city, ..."),
            "500": problem("The model call failed."),
            "503": problem("No models or map are loaded, the inference queue is full, the server is at its limit of concurrent work (`overloaded`, with `Retry-After`), or the request timed out.")
        }
    })
}

/// `POST /v1/waypoints/batch`
pub(super) fn waypoints_batch(config: &ServeConfig) -> Value {
    json!({
        "summary": "Predict waypoints for several frames, answers in order", "operationId": "waypointsBatch",
        "requestBody": { "required": true, "content": { "application/json": {
            "schema": { "type": "object", "required": ["frames"], "additionalProperties": false, "properties": {
                "frames": { "type": "array", "minItems": 1, "maxItems": config.max_frames_per_request, "items": frame(config) } } },
            "example": { "frames": [example_frame(), { "image": EXAMPLE_PNG_BASE64, "speed": 0.0, "region": "MIA-1" }] }
        } } },
        "responses": {
            "200": ok_json("One result per frame.", json!({"type": "object", "required": ["results", "models", "map_version", "filter_max_variance"], "properties": {
                "results": {"type": "array", "items": {"$ref": "#/components/schemas/FrameResult"}},
                "models": {"$ref": "#/components/schemas/Models"}, "map_version": {"type": "string"}, "filter_max_variance": {"type": "number"} }})),
            "400": problem("Body is not JSON; coordinates out of range."),
            "413": problem(&format!("More than {} frames, an image too large, more than {} pixels in all, or the body too large.", config.max_frames_per_request, config.max_pixels_per_request)),
            "415": problem("Content-Type is not application/json."),
            "422": problem("A frame is invalid; the title names it (frames[i].field)."),
            "500": problem("The model call failed."),
            "503": problem("No models or map are loaded, the inference queue is full, the server is at its limit of concurrent work (`overloaded`, with `Retry-After`), or the request timed out.")
        }
    })
}

/// `POST /v1/admin/reload` (documented, as mounted, only with an admin token)
pub(super) fn reload(_: &ServeConfig) -> Value {
    json!({
        "summary": "Reload the region map and models from their configured paths, atomically", "operationId": "reload",
        "security": [{ "bearer": [] }],
        "responses": {
            "200": ok_json("The new generation is serving.", json!({"type": "object", "properties": {
                "generation": {"type": "integer"}, "map_version": {"type": ["string", "null"]},
                "models": {"type": ["array", "null"], "items": {"type": "string"}}, "models_error": {"type": ["string", "null"]} }})),
            "401": problem("Missing or wrong bearer token."),
            "409": problem("The new map or models were refused; the old ones keep serving.")
        }
    })
}

/// The document around `paths` (the route table's operations under their paths): the service's
/// description and the shared schemas.
pub(super) fn document(paths: Value) -> Value {
    let branch = json!({"type": "object", "required": ["waypoints", "variance", "score", "max_variance", "passes_filter"], "properties": {
        "waypoints": {"type": "array", "minItems": WAYPOINTS, "maxItems": WAYPOINTS, "description": "Ensemble mean [x, y], metres, ego frame (x right, y forward), at 0.5, 1.0, ..., 2.5 s.",
            "items": {"type": "array", "minItems": 2, "maxItems": 2, "items": {"type": "number"}}},
        "variance": {"type": "array", "minItems": WAYPOINTS, "maxItems": WAYPOINTS, "items": {"type": "number"}, "description": "Ensemble variance per waypoint, m²."},
        "score": {"type": "number", "description": "The paper's confidence score: variance averaged over the waypoints, m² (lower = more confident)."},
        "max_variance": {"type": "number"},
        "passes_filter": {"type": "boolean", "description": "score <= filter_max_variance (the pseudo-labeller's --max-variance filter)."} }});
    let branches: serde_json::Map<String, Value> = COMMANDS
        .iter()
        .map(|c| (c.to_string(), branch.clone()))
        .collect();
    let frame_result = json!({"type": "object", "required": ["region", "branches", "passes_filter"], "properties": {
        "region": {"type": "object", "properties": {"id": {"type": "string"}, "index": {"type": "integer"}, "city": {"type": "string"},
            "source": {"type": "string", "enum": ["lookup", "nearest_city", "request", "city", "city_gps_outside", "city_origin", "city_origin_gps_outside"]},
            "distance_m": {"type": ["number", "null"]}}},
        "command": command_or_null(),
        "branches": {"type": "object", "required": commands(), "properties": branches},
        "passes_filter": {"type": "boolean", "description": "The command's branch passes the pseudo-label filter; without a command, all three pass."} }});
    let mut prediction = frame_result.clone();
    prediction["properties"]["models"] = json!({"$ref": "#/components/schemas/Models"});
    prediction["properties"]["map_version"] = json!({"type": "string"});
    prediction["properties"]["filter_max_variance"] = json!({"type": "number"});
    let region_answer = json!({"type": "object", "required": ["city", "region", "region_index", "distance_m", "fallback"], "properties": {
        "city": {"type": "string"}, "region": {"type": "string"}, "region_index": {"type": "integer", "minimum": 0},
        "distance_m": {"type": "number", "minimum": 0}, "fallback": {"type": "boolean"} }});
    let mut region_of_point = region_answer.clone();
    for (k, v) in [
        ("lat", json!({"type": "number"})),
        ("lon", json!({"type": "number"})),
        ("city_name", json!({"type": "string"})),
        ("map_version", json!({"type": "string"})),
    ] {
        region_of_point["properties"][k] = v;
    }
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "anyd",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Geo-aware driving: region lookups over a K-means region map, and waypoint predictions of a three-seed ONNX ensemble (AnyD). Errors are RFC 9457 application/problem+json."
        },
        "paths": paths,
        "components": {
            "securitySchemes": { "bearer": { "type": "http", "scheme": "bearer" } },
            "schemas": {
                "Problem": { "type": "object", "required": ["type", "title", "status"], "properties": {
                    "type": {"type": "string"}, "title": {"type": "string"}, "status": {"type": "integer"},
                    "detail": {"type": "string"}, "instance": {"type": "string", "description": "urn:anyd:request:<x-request-id>"} } },
                "RegionAnswer": region_answer,
                "RegionOfPoint": region_of_point,
                "RegionMapSummary": { "type": "object", "required": ["version", "vocabulary", "cities"], "properties": {
                    "version": {"type": "string"}, "schema": {"type": "string"}, "generator": {"type": "string"},
                    "vocabulary": {"type": "array", "items": {"type": "string"}},
                    "cities": {"type": "array", "items": {"type": "object", "properties": {
                        "code": {"type": "string"}, "name": {"type": "string"}, "k": {"type": "integer"}, "geojson": {"type": "string"},
                        "regions": {"type": "array", "items": {"type": "object", "properties": {"id": {"type": "string"}, "index": {"type": "integer"}}}} }}} } },
                "Models": { "type": "object", "properties": {
                    "members": {"type": "array", "items": {"type": "object", "properties": {"file": {"type": "string"}, "sha256": {"type": "string"}}}},
                    "input_size": {"type": "array", "items": {"type": "integer"}} } },
                "FrameResult": frame_result,
                "Prediction": prediction,
                "Readiness": { "type": "object", "required": ["ready", "map", "models"], "properties": {
                    "ready": {"type": "boolean"}, "generation": {"type": "integer"}, "map": {"type": "object"}, "models": {"type": "object"} } }
            }
        }
    })
}
