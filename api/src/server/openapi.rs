//! The OpenAPI 3.1 document served at `/openapi.json`, built in code: one function per route's
//! operation object (the route table, `routes.rs`, names each route's function and puts it under
//! the route's path), and [`document`] around them with the shared schemas.
//!
//! The document is the one a generated client is built from: every request and answer body is a
//! named component schema, a body has one media type per operation (a multipart upload of one
//! frame is its own path), and no schema is a bare `true`/`false`. It says what the server knows:
//! its limits ([`ServeConfig`]) and, with a map loaded, the map's city codes and region ids, as
//! the enums `City` and `RegionId` (so a schema-valid request names only places the map has).
//!
//! `api/tests/openapi.rs` requests every documented path and method and checks the answers'
//! status codes and content types against this document, and compares the served bytes with
//! `api/tests/snapshots/openapi.json`; `api/tests/generated_client.rs` generates a Python client
//! from it and calls the server through it.

use anyd_pseudolabel::{COMMANDS, WAYPOINTS};
use anyd_regions::{RegionIndex, LAT_LIMIT, LON_LIMIT};
use serde_json::{json, Value};

use super::config::ServeConfig;
use super::page;
use super::regions::MAX_WITHIN_M;
use super::waypoints::MAX_SPEED;

/// What a document describes: a configuration (its limits, its routes) and the map it serves.
pub struct Served<'a> {
    pub config: &'a ServeConfig,
    /// The city codes a frame may name (those with a city-level region); `None` without a map.
    cities: Option<Vec<String>>,
    /// The city codes of the map (those with a GeoJSON document).
    map_cities: Option<Vec<String>>,
    /// The map's vocabulary: every region id a frame may name.
    regions: Option<Vec<String>>,
}

impl<'a> Served<'a> {
    /// The document of `config` over `map` (`None`: no map is loaded, so places are any string).
    pub fn new(config: &'a ServeConfig, map: Option<&RegionIndex>) -> Self {
        let codes = |keep: &dyn Fn(&str) -> bool| {
            map.map(|index| {
                index
                    .map()
                    .cities
                    .iter()
                    .map(|c| c.code.clone())
                    .filter(|c| keep(c))
                    .collect::<Vec<_>>()
            })
        };
        Self {
            config,
            cities: codes(&|c| map.is_some_and(|i| i.city_region(c).is_some())),
            map_cities: codes(&|_| true),
            regions: map.map(|index| index.map().vocabulary.clone()),
        }
    }
}

/// A string schema, limited to `values` when they are known.
fn one_of_strings(values: &Option<Vec<String>>, description: &str) -> Value {
    match values {
        Some(values) => json!({"type": "string", "enum": values, "description": description}),
        None => json!({"type": "string", "description": description}),
    }
}

fn schema(name: &str) -> Value {
    json!({ "$ref": format!("#/components/schemas/{name}") })
}

/// `name`'s schema, or `null` (an optional JSON field, as serde's `Option` reads it).
fn schema_or_null(name: &str) -> Value {
    json!({ "anyOf": [schema(name), {"type": "null"}] })
}

fn problem(description: &str) -> Value {
    json!({
        "description": description,
        "content": { "application/problem+json": { "schema": { "$ref": "#/components/schemas/Problem" } } }
    })
}

fn ok_json(description: &str, schema: Value) -> Value {
    json!({ "description": description, "content": { "application/json": { "schema": schema } } })
}

/// A JSON answer whose body is the component schema `name`.
fn ok_named(description: &str, name: &str) -> Value {
    ok_json(description, schema(name))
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

/// The command names, in branch order.
fn commands() -> Vec<Value> {
    COMMANDS.iter().map(|c| json!(c)).collect()
}

/// A real 16×12 PNG (sky over grass), base64: the documented examples must be requests that
/// succeed, so that schema-driven testers (`api/tests/schemathesis.rs`) reach the 200 answers
/// and check them against their schemas.
const EXAMPLE_PNG_BASE64: &str = "iVBORw0KGgoAAAANSUhEUgAAABAAAAAMCAIAAADkharWAAAAHklEQVR42mOsWHCHgRTAxEAiGA4aWB7dSBgNJUIAAP7QBCjtktKLAAAAAElFTkSuQmCC";

/// A point in Miami (a city of the embedded default map and of the test fixture map).
const EXAMPLE_LAT: f64 = 25.76;
const EXAMPLE_LON: f64 = -80.19;

/// What the alternatives of a frame's place say, for their descriptions.
const PLACE_RULE: &str = "Give exactly one of: lat and lon (with city optional, used when the point is outside every city), region alone, or city alone.";

/// The fields every frame has, in JSON: the image, the speed, the command and `within_m`.
fn frame_fields(config: &ServeConfig) -> serde_json::Map<String, Value> {
    let fields = json!({
        "image": { "type": "string", "minLength": 1, "format": "byte", "contentEncoding": "base64", "description": format!("JPEG or PNG bytes, base64 (standard alphabet, padded; a data: URL prefix is accepted); at most {} bytes decoded.", config.max_image_bytes) },
        "speed": { "type": "number", "minimum": 0, "maximum": whole(MAX_SPEED), "description": "Ego speed, m/s." },
        "command": schema_or_null("Command"),
        "within_m": { "type": ["number", "null"], "minimum": 0 }
    });
    match fields {
        Value::Object(fields) => fields,
        _ => unreachable!("an object"),
    }
}

/// One of the JSON frames: the common fields, the place fields `given`, and the other place
/// fields `null` or left out (the handlers refuse unknown fields, so that a typo does not
/// silently drop a setting, and a frame that names no place or two).
fn frame_at(config: &ServeConfig, description: &str, given: &[(&str, Value)]) -> Value {
    let mut properties = frame_fields(config);
    let mut required = vec![json!("image"), json!("speed")];
    for name in ["lat", "lon", "city", "region"] {
        properties.insert(name.into(), json!({"type": "null"}));
    }
    for (name, schema) in given {
        properties.insert(name.to_string(), schema.clone());
        // At a point, the city is optional.
        if !(*name == "city" && given.len() > 1) {
            required.push(json!(name));
        }
    }
    json!({ "type": "object", "description": description, "required": required,
            "additionalProperties": false, "properties": properties })
}

/// The frame of a multipart upload: one object (a generated client sends a form of one schema
/// only), with the place rule as constraints on which fields come together: lat and lon together;
/// region alone; and some place in every form. (No `not` or `if`: schema-driven testers then
/// validate whole forms, which they cannot do with a file in them.)
fn frame_upload(config: &ServeConfig) -> Value {
    json!({ "type": "object", "required": ["image", "speed"], "additionalProperties": false,
        "description": format!("{PLACE_RULE} Text fields are at most 256 bytes."),
        "properties": {
            "image": {"type": "string", "format": "binary", "minLength": 1, "contentMediaType": "application/octet-stream", "description": format!("The JPEG or PNG file; at most {} bytes.", config.max_image_bytes)},
            "speed": {"type": "number", "minimum": 0, "maximum": whole(MAX_SPEED), "description": "Ego speed, m/s."},
            "command": schema("Command"),
            "lat": body_coordinate(LAT_LIMIT), "lon": body_coordinate(LON_LIMIT),
            "within_m": {"type": "number", "minimum": 0},
            "region": schema("RegionId"), "city": schema("City") },
        "dependentRequired": { "lat": ["lon"], "lon": ["lat"] },
        "dependentSchemas": {
            "region": { "propertyNames": { "enum": ["image", "speed", "command", "within_m", "region"] } },
            // Every form has an image: a place, in every form.
            "image": { "anyOf": [{"required": ["lat"]}, {"required": ["region"]}, {"required": ["city"]}] }
        } })
}

fn example_frame() -> Value {
    json!({ "image": EXAMPLE_PNG_BASE64, "speed": 5.0, "command": "forward", "lat": EXAMPLE_LAT, "lon": EXAMPLE_LON })
}

/// `GET /`
pub(super) fn page(_: &Served) -> Value {
    json!({
        "summary": "Map page", "operationId": "page",
        "responses": { "200": { "description": "The HTML map page.", "content": { "text/html": { "schema": { "type": "string" } } } } }
    })
}

/// `GET /assets/{file}`
pub(super) fn asset(_: &Served) -> Value {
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
pub(super) fn healthz(_: &Served) -> Value {
    json!({
        "summary": "Liveness", "operationId": "healthz",
        "responses": { "200": ok_json("The process answers.", json!({"type": "object", "properties": {"status": {"const": "ok"}}})) }
    })
}

/// `GET /readyz`
pub(super) fn readyz(_: &Served) -> Value {
    json!({
        "summary": "Readiness: map and models loaded", "operationId": "readyz",
        "responses": {
            "200": ok_json("Map and models are loaded.", json!({"$ref": "#/components/schemas/Readiness"})),
            "503": ok_json("Something is missing; `map.error` / `models.error` say what.", json!({"$ref": "#/components/schemas/Readiness"}))
        }
    })
}

/// `GET /metrics`
pub(super) fn metrics(_: &Served) -> Value {
    json!({
        "summary": "Prometheus metrics", "operationId": "metrics",
        "responses": { "200": { "description": "Text exposition format 0.0.4.", "content": { "text/plain": { "schema": { "type": "string" } } } } }
    })
}

/// `GET /openapi.json`
pub(super) fn openapi(_: &Served) -> Value {
    json!({
        "summary": "This document", "operationId": "openapi",
        "responses": { "200": ok_json("OpenAPI 3.1.", json!({"type": "object"})) }
    })
}

/// `GET /v1/region`
pub(super) fn region(_: &Served) -> Value {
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
            "200": ok_named("The point's region.", "RegionOfPoint"),
            "400": problem("lat/lon missing, not numbers, NaN or out of range; within_m invalid."),
            "404": problem("The point is outside every city (and none is within within_m)."),
            "503": problem("No region map is loaded.")
        }
    })
}

/// `GET /v1/regions`
pub(super) fn regions(_: &Served) -> Value {
    json!({
        "summary": "The region map: cities, K, region ids, vocabulary, version", "operationId": "regions",
        "responses": {
            "200": ok_named("The map.", "RegionMapSummary"),
            "503": problem("No region map is loaded.")
        }
    })
}

/// `POST /v1/regions/lookup`
pub(super) fn lookup_batch(served: &Served) -> Value {
    let config = served.config;
    let body = json!({ "required": true, "content": { "application/json": {
        "schema": { "oneOf": [
            { "type": "array", "maxItems": config.max_lookup_batch, "items": schema("Point") },
            schema("PointFeatureCollection")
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
            "200": ok_named("One result per point; null outside every city.", "LookupResults"),
            "400": problem("Body is not JSON, or a point's coordinates are out of range."),
            "413": problem(&format!("More than {} points, or a body over {} bytes.", config.max_lookup_batch, config.max_body_bytes)),
            "415": problem("Content-Type is not application/json."),
            "422": problem("The body has the wrong shape; the title names the element."),
            "503": problem("No region map is loaded.")
        }
    })
}

/// `GET /v1/regions/{city}.geojson`
pub(super) fn city_geojson(served: &Served) -> Value {
    let city = match &served.map_cities {
        Some(codes) => json!({ "type": "string", "enum": codes }),
        None => json!({ "type": "string" }),
    };
    json!({
        "summary": "A city's region cells and centroids, GeoJSON (RFC 7946)", "operationId": "cityGeojson",
        "parameters": [
            { "name": "city", "in": "path", "required": true, "description": "City code, e.g. MIA.", "example": "MIA", "schema": city },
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

/// The answers of both single-frame operations.
fn waypoints_responses(config: &ServeConfig) -> Value {
    json!({
        "200": ok_named("Ensemble statistics per command branch.", "Prediction"),
        "400": problem("Body is not JSON / not readable multipart; coordinates out of range."),
        "413": problem(&format!("Image over {} bytes or {} pixels, or body over {} bytes.", config.max_image_bytes, config.max_decoding_pixels.min(config.max_pixels_per_request), config.max_body_bytes)),
        "415": problem("Content-Type is neither application/json nor multipart/form-data."),
        "422": problem("A field is missing or invalid: image not a JPEG/PNG, unknown region id, point outside every city, ..."),
        "500": problem("The model call failed."),
        "503": problem("No models or map are loaded, the inference queue is full, the server is at its limit of concurrent work (`overloaded`, with `Retry-After`), or the request timed out.")
    })
}

/// `POST /v1/waypoints`
pub(super) fn waypoints(served: &Served) -> Value {
    json!({
        "summary": "Predict waypoints for one frame", "operationId": "waypoints",
        "description": "The frame as JSON, its image base64. (This path also takes the multipart form of /v1/waypoints/upload.)",
        "requestBody": { "required": true, "content": {
            "application/json": { "schema": schema("Frame"), "example": example_frame() }
        } },
        "responses": waypoints_responses(served.config)
    })
}

/// `POST /v1/waypoints/upload`
pub(super) fn waypoints_upload(served: &Served) -> Value {
    json!({
        "summary": "Predict waypoints for one frame, its image a file of a multipart form", "operationId": "waypointsUpload",
        "description": "As /v1/waypoints, the frame a multipart/form-data form: the image as the file part `image`, the other fields as text parts.",
        "requestBody": { "required": true, "content": {
            "multipart/form-data": { "schema": schema("FrameUpload") }
        } },
        "responses": waypoints_responses(served.config)
    })
}

/// `POST /v1/waypoints/batch`
pub(super) fn waypoints_batch(served: &Served) -> Value {
    let config = served.config;
    json!({
        "summary": "Predict waypoints for several frames, answers in order", "operationId": "waypointsBatch",
        "requestBody": { "required": true, "content": { "application/json": {
            "schema": schema("FrameBatch"),
            "example": { "frames": [example_frame(), { "image": EXAMPLE_PNG_BASE64, "speed": 0.0, "region": "MIA-1" }] }
        } } },
        "responses": {
            "200": ok_named("One result per frame.", "BatchPrediction"),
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
pub(super) fn reload(_: &Served) -> Value {
    json!({
        "summary": "Reload the region map and models from their configured paths, atomically", "operationId": "reload",
        "security": [{ "bearer": [] }],
        "responses": {
            "200": ok_named("The new generation is serving.", "ReloadReport"),
            "401": problem("Missing or wrong bearer token."),
            "409": problem("The new map or models were refused; the old ones keep serving.")
        }
    })
}

/// The schemas of the requests' frames and points: the frames' places (with the map's cities and
/// region ids when they are known), a JSON frame in its three alternatives, the multipart frame,
/// a batch, and the lookup's points.
fn request_schemas(served: &Served) -> serde_json::Map<String, Value> {
    let config = served.config;
    let point = json!({ "type": "object", "required": ["lat", "lon"], "properties": {
        "lat": body_coordinate(LAT_LIMIT), "lon": body_coordinate(LON_LIMIT) } });
    let geometry = json!({ "type": "object", "required": ["type", "coordinates"], "properties": {
        "type": {"const": "Point"},
        "coordinates": {"type": "array", "minItems": 2, "prefixItems": [body_coordinate(LON_LIMIT), body_coordinate(LAT_LIMIT)]} } });
    let schemas = json!({
        "Command": { "type": "string", "enum": commands(), "description": "A navigation command, in branch order." },
        "City": one_of_strings(&served.cities, "A city code of the region map (e.g. MIA)."),
        "RegionId": one_of_strings(&served.regions, "A region id of the region map's vocabulary (e.g. MIA-1, or a city-level id such as MIA)."),
        "FrameAtPoint": frame_at(config, "A frame where GPS says: lat and lon, looked up in the region map; with a city too, the city's region when the point is outside every city.",
            &[("lat", body_coordinate(LAT_LIMIT)), ("lon", body_coordinate(LON_LIMIT)), ("city", schema_or_null("City"))]),
        "FrameInRegion": frame_at(config, "A frame conditioned on a region id.", &[("region", schema("RegionId"))]),
        "FrameInCity": frame_at(config, "A frame without GPS: its city's city-level region.", &[("city", schema("City"))]),
        "Frame": { "description": PLACE_RULE, "oneOf": [schema("FrameAtPoint"), schema("FrameInRegion"), schema("FrameInCity")] },
        "FrameUpload": frame_upload(config),
        "FrameBatch": { "type": "object", "required": ["frames"], "additionalProperties": false, "properties": {
            "frames": { "type": "array", "minItems": 1, "maxItems": config.max_frames_per_request, "items": schema("Frame") } } },
        "Point": point,
        "PointFeature": { "type": "object", "required": ["geometry"], "properties": { "geometry": schema("PointGeometry") } },
        "PointGeometry": geometry,
        "PointFeatureCollection": { "type": "object", "description": "GeoJSON FeatureCollection of Point features (coordinates [lon, lat]).", "required": ["type", "features"],
            "properties": { "type": {"const": "FeatureCollection"}, "features": {"type": "array", "maxItems": config.max_lookup_batch, "items": schema("PointFeature") } } }
    });
    match schemas {
        Value::Object(schemas) => schemas,
        _ => unreachable!("an object"),
    }
}

/// The document around `paths` (the route table's operations under their paths): the service's
/// description and the shared schemas.
pub(super) fn document(served: &Served, paths: Value) -> Value {
    let branch = json!({"type": "object", "required": ["waypoints", "variance", "score", "max_variance", "passes_filter"], "properties": {
        "waypoints": {"type": "array", "minItems": WAYPOINTS, "maxItems": WAYPOINTS, "description": "Ensemble mean [x, y], metres, ego frame (x right, y forward), at 0.5, 1.0, ..., 2.5 s.",
            "items": {"type": "array", "minItems": 2, "maxItems": 2, "items": {"type": "number"}}},
        "variance": {"type": "array", "minItems": WAYPOINTS, "maxItems": WAYPOINTS, "items": {"type": "number"}, "description": "Ensemble variance per waypoint, m²."},
        "score": {"type": "number", "description": "The paper's confidence score: variance averaged over the waypoints, m² (lower = more confident)."},
        "max_variance": {"type": "number"},
        "passes_filter": {"type": "boolean", "description": "score <= filter_max_variance (the pseudo-labeller's --max-variance filter)."} }});
    let branches: serde_json::Map<String, Value> = COMMANDS
        .iter()
        .map(|c| (c.to_string(), schema("Branch")))
        .collect();
    let frame_result = json!({"type": "object", "required": ["region", "branches", "passes_filter"], "properties": {
        "region": schema("UsedRegion"),
        "command": schema_or_null("Command"),
        "branches": schema("Branches"),
        "passes_filter": {"type": "boolean", "description": "The command's branch passes the pseudo-label filter; without a command, all three pass."} }});
    let mut prediction = frame_result.clone();
    prediction["properties"]["models"] = schema("Models");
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
    let mut schemas = request_schemas(served);
    let answers = json!({
        "Problem": { "type": "object", "required": ["type", "title", "status"], "properties": {
            "type": {"type": "string"}, "title": {"type": "string"}, "status": {"type": "integer"},
            "detail": {"type": "string"}, "instance": {"type": "string", "description": "urn:anyd:request:<x-request-id>"} } },
        "RegionAnswer": region_answer,
        "RegionOfPoint": region_of_point,
        "LookupResults": {"type": "object", "required": ["map_version", "count", "results"], "properties": {
            "map_version": {"type": "string"}, "count": {"type": "integer"},
            "results": {"type": "array", "items": schema_or_null("RegionAnswer")} }},
        "RegionMapSummary": { "type": "object", "required": ["version", "vocabulary", "cities"], "properties": {
            "version": {"type": "string"}, "schema": {"type": "string"}, "generator": {"type": "string"},
            "vocabulary": {"type": "array", "items": {"type": "string"}},
            "cities": {"type": "array", "items": schema("MapCity")} } },
        "MapCity": {"type": "object", "properties": {
            "code": {"type": "string"}, "name": {"type": "string"}, "k": {"type": "integer"}, "geojson": {"type": "string"},
            "regions": {"type": "array", "items": schema("MapRegion")} }},
        "MapRegion": {"type": "object", "properties": {"id": {"type": "string"}, "index": {"type": "integer"}}},
        "Models": { "type": "object", "properties": {
            "members": {"type": "array", "items": schema("ModelMember")},
            "input_size": {"type": "array", "items": {"type": "integer"}} } },
        "ModelMember": {"type": "object", "properties": {"file": {"type": "string"}, "sha256": {"type": "string"}}},
        "Branch": branch,
        "Branches": {"type": "object", "required": commands(), "properties": branches},
        "UsedRegion": {"type": "object", "properties": {"id": {"type": "string"}, "index": {"type": "integer"}, "city": {"type": "string"},
            "source": {"type": "string", "enum": ["lookup", "nearest_city", "request", "city", "city_gps_outside", "city_origin", "city_origin_gps_outside"]},
            "distance_m": {"type": ["number", "null"]}}},
        "FrameResult": frame_result,
        "Prediction": prediction,
        "BatchPrediction": {"type": "object", "required": ["results", "models", "map_version", "filter_max_variance"], "properties": {
            "results": {"type": "array", "items": schema("FrameResult")},
            "models": schema("Models"), "map_version": {"type": "string"}, "filter_max_variance": {"type": "number"} }},
        "ReloadReport": {"type": "object", "properties": {
            "generation": {"type": "integer"}, "map_version": {"type": ["string", "null"]},
            "models": {"type": ["array", "null"], "items": {"type": "string"}}, "models_error": {"type": ["string", "null"]} }},
        "Readiness": { "type": "object", "required": ["ready", "map", "models"], "properties": {
            "ready": {"type": "boolean"}, "generation": {"type": "integer"}, "map": {"type": "object"}, "models": {"type": "object"} } }
    });
    if let Value::Object(answers) = answers {
        schemas.extend(answers);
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
            "schemas": schemas
        }
    })
}
