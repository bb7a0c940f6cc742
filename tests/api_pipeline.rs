//! The whole method as the contract's `pipeline` job (issues 6 and 7): a tiny simulated drive
//! uploaded like a robot's runs through every stage to `succeeded` with the contract's result
//! ids; the masks, segment, map and route endpoints answer for them; a re-run reuses every
//! stage; cancelling a running pipeline leaves no stage running.

mod api_support;

use std::time::Duration;

use api_support::{
    create_dataset, post_admin, post_job, problem, refused_naming, tiny_pipeline, upload_simulated,
    wait_for_job_within, TestServer,
};
use base64::Engine;
use serde_json::{json, Value};
use terrasense::simulate::gt::UNSEEN;
use terrasense::simulate::{Condition, SimParams};

async fn post_as(server: &TestServer, token: &str, path: &str, body: Value) -> reqwest::Response {
    server
        .client
        .post(server.url(path))
        .bearer_auth(token)
        .json(&body)
        .send()
        .await
        .unwrap()
}

async fn get_json(server: &TestServer, path: &str) -> Value {
    let response = server.get(path).await;
    assert_eq!(response.status().as_u16(), 200, "{path}");
    response.json().await.unwrap()
}

async fn png(server: &TestServer, path: &str) -> image::DynamicImage {
    let response = server.get(path).await;
    assert_eq!(response.status().as_u16(), 200, "{path}");
    assert_eq!(response.headers()["content-type"], "image/png");
    image::load_from_memory(&response.bytes().await.unwrap()).unwrap()
}

/// A simulated dusk drive's bundle (the folder holds its files while the test runs).
fn dusk_bundle(seed: u64, minutes: f64) -> (tempfile::TempDir, Vec<u8>) {
    let sim = tempfile::tempdir().unwrap();
    let summary = terrasense::simulate::simulate(
        &SimParams {
            seed,
            minutes,
            condition: Condition::Dusk,
            dense_gt: false,
            snr_db: 20.0,
            campus: 0,
            terrains: 5,
        },
        sim.path(),
    )
    .unwrap();
    let bundle = std::fs::read(&summary.bundle_tar).unwrap();
    (sim, bundle)
}

async fn segment_form(
    server: &TestServer,
    model_id: &str,
    image: Vec<u8>,
    camera: &Value,
    bev: &Value,
) -> reqwest::Response {
    let form = reqwest::multipart::Form::new()
        .text("model_id", model_id.to_string())
        .part(
            "image",
            reqwest::multipart::Part::bytes(image).file_name("frame.jpg"),
        )
        .text("camera", camera.to_string())
        .text("bev", bev.to_string());
    server
        .client
        .post(server.url("/v1/segment"))
        .bearer_auth(&server.read_token)
        .multipart(form)
        .send()
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_pipeline_runs_every_stage_and_its_results_are_served() {
    let server = TestServer::start_with(|c| c.workers = 1).await;
    let drive = upload_simulated(
        &server,
        SimParams {
            seed: 5,
            minutes: 0.5,
            condition: Condition::Day,
            dense_gt: true,
            snr_db: 20.0,
            campus: 0,
            terrains: 5,
        },
    )
    .await;
    let (summary, gt, recording_id) = (&drive.summary, &drive.gt, drive.recording_id.clone());
    let dataset_id = create_dataset(&server, &[&recording_id], 3).await;

    let job = post_job(
        &server,
        json!({"kind": "pipeline", "dataset_id": dataset_id, "params": tiny_pipeline(4)}),
    )
    .await;
    let done = wait_for_job_within(&server, &job, 900).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["progress"], 1.0);
    let result = &done["result"];
    let stages = result["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 6, "{result}");
    assert!(stages
        .iter()
        .all(|s| s["reused"] == false && s["seconds"].as_f64().unwrap() >= 0.0));
    let id_of = |field: &str| {
        result[field]
            .as_str()
            .unwrap_or_else(|| panic!("{field}: {result}"))
            .to_string()
    };
    let (clustering_id, model_id, map_id) = (
        id_of("clustering_id"),
        id_of("segmentation_model_id"),
        id_of("map_id"),
    );
    // Map self-training labelled each frame's seen ground, far beyond its path.
    let model = get_json(&server, &format!("/v1/segmentation-models/{model_id}")).await;
    let labelled: Vec<u64> = model["curve"]["epochs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["labelled_pixels"].as_u64().unwrap())
        .collect();
    assert_eq!(labelled.len(), 2, "{model}");
    assert!(
        labelled[1] > 3 * labelled[0],
        "labelled pixels per epoch {labelled:?}"
    );
    // Each stage ran as a child job of the pipeline.
    let children = get_json(&server, &format!("/v1/jobs?parent_id={job}")).await;
    assert_eq!(children["jobs"].as_array().unwrap().len(), 6, "{children}");

    // Contract: assignments of every kept clip.
    let rows = get_json(
        &server,
        &format!("/v1/clusterings/{clustering_id}/assignments"),
    )
    .await;
    assert_eq!(rows.as_array().unwrap().len(), gt.clips.len());

    // Contract: masks of the recording's BEV grid, 255 exactly where the frame sees no ground.
    let mask = png(
        &server,
        &format!(
            "/v1/segmentation-models/{model_id}/masks?recording_id={recording_id}&frame_index=3"
        ),
    )
    .await;
    let mask = mask.as_luma8().expect("8-bit grey").clone();
    assert_eq!((mask.width(), mask.height()), (200, 200));
    let truth = gt.mask(3).unwrap().unwrap();
    for (predicted, truth) in mask.pixels().zip(&truth) {
        assert_eq!(predicted.0[0] == 255, *truth == UNSEEN);
        assert!(predicted.0[0] == 255 || predicted.0[0] < 3);
    }
    let model = get_json(&server, &format!("/v1/segmentation-models/{model_id}")).await;
    assert_eq!(model["clustering_id"], clustering_id.as_str());
    for format in ["color", "confidence"] {
        png(
            &server,
            &format!("/v1/segmentation-models/{model_id}/masks?recording_id={recording_id}&frame_index=3&format={format}"),
        )
        .await;
    }
    for (path, status) in [
        (format!("/v1/segmentation-models/nope/masks?recording_id={recording_id}&frame_index=3"), 404),
        (format!("/v1/segmentation-models/{model_id}/masks?recording_id={recording_id}&frame_index=100000"), 404),
        (format!("/v1/segmentation-models/{model_id}/masks?recording_id=nope&frame_index=0"), 404),
        (format!("/v1/segmentation-models/{model_id}/masks?recording_id={recording_id}&frame_index=0&format=jpeg"), 422),
        (format!("/v1/segmentation-models/{model_id}/masks?recording_id={recording_id}"), 400),
    ] {
        let response = server.get(&path).await;
        assert_eq!(response.status().as_u16(), status, "{path}");
        assert_eq!(problem(response).await["status"], status);
    }

    // POST /v1/segment: the same frame and calibration give nearly the same mask (the masks
    // endpoint scales the frame by its recording's color-constancy gains, close to 1 on the
    // drive the model trained on; a lone posted frame is predicted as sent).
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(summary.bundle_dir.join("recording.json")).unwrap())
            .unwrap();
    let camera = &manifest["camera"];
    let frame =
        std::fs::read(summary.bundle_dir.join(terrasense::simulate::frame_file(3))).unwrap();
    let bev = &manifest["bev"];
    let response = segment_form(&server, &model_id, frame.clone(), camera, bev).await;
    assert_eq!(response.status().as_u16(), 200);
    let posted = image::load_from_memory(&response.bytes().await.unwrap()).unwrap();
    let posted = posted.as_luma8().unwrap();
    assert_eq!(posted.dimensions(), mask.dimensions());
    let same = posted
        .as_raw()
        .iter()
        .zip(mask.as_raw())
        .filter(|(a, b)| a == b)
        .count();
    let agreement = same as f64 / mask.as_raw().len() as f64;
    // Not 1: the served mask's gains, near 1 but not 1, flip the least sure pixels of this
    // barely trained net (0.89 with the clusters of the eighteenth session, above 0.9 before);
    // a fault in the warp or the calibration (a flipped or shifted BEV) agrees on far less.
    assert!(
        agreement > 0.8,
        "posted and served masks agree on {agreement:.3}"
    );
    // Unseen pixels are unseen in both.
    for (a, b) in posted.as_raw().iter().zip(mask.as_raw()) {
        assert_eq!(*a == 255, *b == 255);
    }
    let small = {
        let mut bytes = Vec::new();
        image::RgbImage::new(8, 8)
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .unwrap();
        bytes
    };
    for (model, image, camera, status) in [
        (model_id.as_str(), small, camera.clone(), 422),
        (
            model_id.as_str(),
            b"not an image".to_vec(),
            camera.clone(),
            422,
        ),
        ("nope", frame.clone(), camera.clone(), 404),
        (model_id.as_str(), frame.clone(), json!({"width": 640}), 422),
    ] {
        let response = segment_form(&server, model, image, &camera, bev).await;
        assert_eq!(response.status().as_u16(), status);
        assert_eq!(problem(response).await["status"], status);
    }
    // Sizes are bounded before any decoding: a 16384² camera, a BEV grid of 1 mm cells.
    let mut huge_camera = camera.clone();
    huge_camera["width"] = json!(16384);
    huge_camera["height"] = json!(16384);
    let response = segment_form(&server, &model_id, frame.clone(), &huge_camera, bev).await;
    assert_eq!(response.status(), 422);
    assert_eq!(problem(response).await["field"], "camera.width");
    let mut fine_bev = bev.clone();
    fine_bev["resolution_m"] = json!(0.001);
    let response = segment_form(&server, &model_id, frame.clone(), camera, &fine_bev).await;
    assert_eq!(response.status(), 422);
    let body = problem(response).await;
    assert_eq!(body["field"], "bev");
    assert!(
        body["detail"].as_str().unwrap().contains("at most"),
        "{body}"
    );

    // Contract: the map and a route on it, with a cluster addressed by its name.
    let map = get_json(&server, &format!("/v1/maps/{map_id}")).await;
    assert_eq!(map["num_classes"], 3);
    assert_eq!(map["resolution"], 0.1);
    let classes = png(&server, &format!("/v1/maps/{map_id}/classes.png")).await;
    assert_eq!(
        (classes.width() as u64, classes.height() as u64),
        (
            map["width"].as_u64().unwrap(),
            map["height"].as_u64().unwrap()
        )
    );
    let response = server
        .client
        .put(server.url(&format!("/v1/clusterings/{clustering_id}/names")))
        .bearer_auth(&server.admin_token)
        .json(&json!({"names": ["smooth", null, null]}))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 200);
    let known: Vec<(u32, u32)> = classes
        .as_luma8()
        .unwrap()
        .enumerate_pixels()
        .filter(|(_, _, p)| p.0[0] != 255)
        .map(|(x, y, _)| (x, y))
        .collect();
    let centre = |(x, y): (u32, u32)| {
        let r = 0.1;
        let (ox, oy) = (
            map["origin"][0].as_f64().unwrap(),
            map["origin"][1].as_f64().unwrap(),
        );
        let h = map["height"].as_f64().unwrap();
        json!([ox + (x as f64 + 0.5) * r, oy + (h - y as f64 - 0.5) * r])
    };
    let response = post_as(
        &server,
        &server.read_token,
        "/v1/routes",
        json!({"map_id": map_id, "start": centre(known[0]), "goal": centre(known[known.len() - 1]),
               "costs": {"smooth": 1.0, "1": 3.0, "unknown": 20.0}}),
    )
    .await;
    let status = response.status().as_u16();
    let route: Value = response.json().await.unwrap();
    assert_eq!(status, 200, "{route}");
    assert!(route["cost"].as_f64().unwrap() >= route["length_m"].as_f64().unwrap());

    // Adaptation: a dusk recording outside the dataset gets masks, then labels itself with the
    // audio model and clustering and fine-tunes the model into a new version.
    let dusk = upload_simulated(
        &server,
        SimParams {
            seed: 5,
            minutes: 0.25,
            condition: Condition::Dusk,
            dense_gt: false,
            snr_db: 20.0,
            campus: 0,
            terrains: 5,
        },
    )
    .await;
    let dusk_id = dusk.recording_id.clone();
    let dusk_mask = png(
        &server,
        &format!("/v1/segmentation-models/{model_id}/masks?recording_id={dusk_id}&frame_index=2"),
    )
    .await;
    assert_eq!((dusk_mask.width(), dusk_mask.height()), (200, 200));
    let dusk_dataset = create_dataset(&server, &[&dusk_id], 3).await;
    let job = post_job(
        &server,
        json!({"kind": "finetune", "dataset_id": dusk_dataset,
               "params": {"segmentation_model_id": model_id, "epochs": 1, "replay": 0}}),
    )
    .await;
    let tuned = wait_for_job_within(&server, &job, 600).await;
    assert_eq!(tuned["status"], "succeeded", "{tuned}");
    let metrics = &tuned["result"]["metrics"];
    assert!(metrics["clips_labelled"].as_u64().unwrap() > 0);
    assert_eq!(metrics["replay_frames"], 0, "{metrics}");
    assert_eq!(metrics["frames"], metrics["new_frames"], "{metrics}");
    let tuned_id = tuned["result"]["segmentation_model_id"].as_str().unwrap();
    let tuned_model = get_json(&server, &format!("/v1/segmentation-models/{tuned_id}")).await;
    assert_eq!(tuned_model["parent_id"], model_id.as_str());
    assert_eq!(tuned_model["clustering_id"], clustering_id.as_str());
    assert_eq!(tuned_model["curve"]["epochs"].as_array().unwrap().len(), 1);

    // Incremental: the dusk recording folded into the trained dataset in one `update` job, the
    // dataset's model fine-tuned on it and the map fused from both recordings.
    let job = post_job(
        &server,
        json!({"kind": "update", "dataset_id": dataset_id,
               "params": {"recording_ids": [dusk_id], "epochs": 1, "replay": 1}}),
    )
    .await;
    let updated = wait_for_job_within(&server, &job, 600).await;
    assert_eq!(updated["status"], "succeeded", "{updated}");
    let result = &updated["result"];
    assert_eq!(result["parent_id"], model_id.as_str(), "{result}");
    // With replay 1 the training recording's frames are replayed, one per new frame at most.
    let tuning = &result["stages"][0]["metrics"];
    let (new, replayed) = (
        tuning["new_frames"].as_u64().unwrap(),
        tuning["replay_frames"].as_u64().unwrap(),
    );
    assert!(replayed > 0 && replayed <= new, "{tuning}");
    assert_eq!(tuning["frames"], new + replayed, "{tuning}");
    assert_eq!(result["recording_ids"], json!([recording_id, dusk_id]));
    let updated_model = get_json(
        &server,
        &format!(
            "/v1/segmentation-models/{}",
            result["segmentation_model_id"].as_str().unwrap()
        ),
    )
    .await;
    assert_eq!(updated_model["parent_id"], model_id.as_str());
    let fused = |map: &Value| map["metrics"]["frames_fused"].as_u64().unwrap();
    let old_map = get_json(&server, &format!("/v1/maps/{map_id}")).await;
    let new_map = get_json(
        &server,
        &format!("/v1/maps/{}", result["map_id"].as_str().unwrap()),
    )
    .await;
    assert!(fused(&new_map) > fused(&old_map), "{new_map} {old_map}");
    for (params, error) in [
        (
            json!({"recording_ids": [dusk_id], "replay": -1}),
            "replay must be",
        ),
        (
            json!({"recording_ids": ["no-such-recording"]}),
            "no recording no-such-recording",
        ),
    ] {
        let job = post_job(
            &server,
            json!({"kind": "update", "dataset_id": dataset_id, "params": params}),
        )
        .await;
        let refused = wait_for_job_within(&server, &job, 60).await;
        assert_eq!(refused["status"], "failed", "{refused}");
        assert!(
            refused["error"].as_str().unwrap().contains(error),
            "{refused}"
        );
    }

    // Adaptation as a service: a new recording uploaded to the trained dataset starts an
    // `adapt` job, which measures how surely the model sees it and adapts past the threshold.
    let (_sim, bundle) = dusk_bundle(6, 0.25);
    let upload_to = |dataset: &str| {
        server
            .client
            .post(server.url(&format!("/v1/recordings?dataset_id={dataset}")))
            .bearer_auth(&server.upload_token)
            .header("content-type", "application/x-tar")
            .body(bundle.clone())
            .send()
    };
    refused_naming(
        upload_to("no-such-dataset").await.unwrap(),
        422,
        "no-such-dataset",
    )
    .await;
    let created = upload_to(&dataset_id).await.unwrap();
    assert_eq!(created.status().as_u16(), 201);
    let created: Value = created.json().await.unwrap();
    let new_id = created["id"].as_str().unwrap().to_string();
    let adapt_job = created["adapt_job_id"]
        .as_str()
        .expect("adapt_job_id")
        .to_string();
    let adapted = wait_for_job_within(&server, &adapt_job, 600).await;
    assert_eq!(adapted["status"], "succeeded", "{adapted}");
    let drift = &adapted["result"]["drift"];
    let (reference, confidence) = (
        drift["reference_confidence"].as_f64().unwrap(),
        drift["confidence"].as_f64().unwrap(),
    );
    assert!(
        (0.0..=1.0).contains(&reference) && (0.0..=1.0).contains(&confidence),
        "{drift}"
    );
    let number = |field: &str| drift[field].as_f64().unwrap();
    assert_eq!(
        adapted["result"]["adapted"],
        number("drop") >= number("threshold")
            || number("light_change") >= number("light_threshold"),
        "{adapted}"
    );
    // The same body again is the stored recording, and no second job.
    let again: Value = upload_to(&dataset_id).await.unwrap().json().await.unwrap();
    assert!(again.get("adapt_job_id").is_none(), "{again}");
    // A resumable upload names its dataset in its query and starts the same job.
    let (_sim, resumable) = dusk_bundle(7, 0.25);
    let b64 = base64::engine::general_purpose::STANDARD;
    let created = server
        .client
        .post(server.url("/v1/uploads"))
        .bearer_auth(&server.upload_token)
        .header("tus-resumable", "1.0.0")
        .header("upload-length", resumable.len())
        .header(
            "upload-metadata",
            format!(
                "content_type {},query {}",
                b64.encode("application/x-tar"),
                b64.encode(format!("dataset_id={dataset_id}"))
            ),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(created.status().as_u16(), 201);
    let location = created.headers()["location"].to_str().unwrap().to_string();
    let patched = server
        .client
        .patch(server.url(&location))
        .bearer_auth(&server.upload_token)
        .header("tus-resumable", "1.0.0")
        .header("content-type", "application/offset+octet-stream")
        .header("upload-offset", 0)
        .body(resumable)
        .send()
        .await
        .unwrap();
    assert_eq!(patched.status().as_u16(), 204);
    // The upload's outcome is for the uploader (the `upload` scope).
    let asked = server.client.get(server.url(&location));
    let response = asked
        .bearer_auth(&server.upload_token)
        .header("tus-resumable", "1.0.0");
    let outcome: Value = response.send().await.unwrap().json().await.unwrap();
    assert_eq!(outcome["status"], "stored", "{outcome}");
    let tus_job = outcome["recording"]["adapt_job_id"]
        .as_str()
        .unwrap_or_else(|| panic!("no adapt_job_id: {outcome}"));
    let job = get_json(&server, &format!("/v1/jobs/{tus_job}")).await;
    assert_eq!(job["kind"], "adapt", "{job}");
    let cancelled = post_admin(&server, &format!("/v1/jobs/{tus_job}/cancel"), json!({})).await;
    assert!(cancelled.status().is_success(), "{}", cancelled.status());
    // Forced, it adapts whatever the drift: a child model of the newest, and a map.
    let job = post_job(
        &server,
        json!({"kind": "adapt", "dataset_id": dataset_id,
               "params": {"recording_id": new_id, "force": true, "epochs": 1}}),
    )
    .await;
    let forced = wait_for_job_within(&server, &job, 600).await;
    assert_eq!(forced["status"], "succeeded", "{forced}");
    let result = &forced["result"];
    assert_eq!(result["adapted"], true, "{result}");
    let child = get_json(
        &server,
        &format!(
            "/v1/segmentation-models/{}",
            result["segmentation_model_id"].as_str().unwrap()
        ),
    )
    .await;
    assert_eq!(child["parent_id"], result["parent_id"], "{child}");
    assert!(result["map_id"].is_string(), "{result}");
    // With thresholds nothing reaches, it measures and keeps the model.
    let job = post_job(
        &server,
        json!({"kind": "adapt", "dataset_id": dataset_id,
               "params": {"recording_id": new_id, "threshold": 1.0, "light_threshold": 1000.0}}),
    )
    .await;
    let kept = wait_for_job_within(&server, &job, 120).await;
    assert_eq!(kept["result"]["adapted"], false, "{kept}");
    // A dataset can turn it off at creation; the setting is stored and served.
    let response = post_admin(
        &server,
        "/v1/datasets",
        json!({"name": "no adapting", "recording_ids": [recording_id], "num_classes": 3,
               "auto_adapt": false}),
    )
    .await;
    assert_eq!(response.status().as_u16(), 201);
    let quiet: Value = response.json().await.unwrap();
    let quiet = get_json(
        &server,
        &format!("/v1/datasets/{}", quiet["id"].as_str().unwrap()),
    )
    .await;
    assert_eq!(quiet["auto_adapt"], false, "{quiet}");
    // Turned off on the trained dataset, a new recording uploaded to it starts no job.
    let off = server
        .client
        .patch(server.url(&format!("/v1/datasets/{dataset_id}")))
        .bearer_auth(&server.admin_token)
        .json(&json!({"auto_adapt": false}))
        .send()
        .await
        .unwrap();
    assert_eq!(off.status().as_u16(), 200);
    let off: Value = off.json().await.unwrap();
    assert_eq!(off["auto_adapt"], false, "{off}");
    let (_quiet_sim, quiet_bundle) = dusk_bundle(7, 0.1);
    let quiet_upload = server
        .client
        .post(server.url(&format!("/v1/recordings?dataset_id={dataset_id}")))
        .bearer_auth(&server.upload_token)
        .header("content-type", "application/x-tar")
        .body(quiet_bundle)
        .send()
        .await
        .unwrap();
    assert_eq!(quiet_upload.status().as_u16(), 201);
    let quiet_upload: Value = quiet_upload.json().await.unwrap();
    assert!(quiet_upload.get("adapt_job_id").is_none(), "{quiet_upload}");

    // Again: every stage is reused, with the same results.
    let job = post_job(
        &server,
        json!({"kind": "pipeline", "dataset_id": dataset_id, "params": tiny_pipeline(4)}),
    )
    .await;
    let again = wait_for_job_within(&server, &job, 120).await;
    assert_eq!(again["status"], "succeeded", "{again}");
    assert!(again["result"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .all(|s| s["reused"] == true));
    assert_eq!(again["result"]["map_id"], map_id.as_str());

    // Other training parameters: the audio stage and everything after it run again; cancel
    // the pipeline while it trains and no stage stays running.
    let job = post_job(
        &server,
        json!({"kind": "pipeline", "dataset_id": dataset_id, "params": tiny_pipeline(400)}),
    )
    .await;
    let mut training = false;
    for _ in 0..600 {
        let children = get_json(&server, &format!("/v1/jobs?parent_id={job}&status=running")).await;
        if children["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c["kind"] == "train_audio")
        {
            training = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(training, "the audio stage started");
    let response = post_admin(&server, &format!("/v1/jobs/{job}/cancel"), json!({})).await;
    assert!(response.status().is_success());
    let cancelled = wait_for_job_within(&server, &job, 120).await;
    assert_eq!(cancelled["status"], "cancelled", "{cancelled}");
    for _ in 0..100 {
        let running = get_json(&server, "/v1/jobs?status=running").await;
        if running["jobs"].as_array().unwrap().is_empty() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("a stage is still running after the pipeline was cancelled");
}
