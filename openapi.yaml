openapi: 3.1.0
info:
  title: terrasense
  version: 0.1.0
  summary: Self-supervised terrain classification from wheel sounds, as a service.
  description: |
    The core of this API is the public contract (shared/CONTRACT.md §3); the service offers more
    (listings, deletes, job events, metrics). Every error is an RFC 9457 problem document
    (`application/problem+json`) with `type` = `urn:terrasense:problem:<slug>`, `title`,
    `status`, `detail`, `instance` (the request id, also in the `x-request-id` header) and,
    where they apply, `file`, `line` (1-based) and `field` (a dotted JSON path or a CSV column);
    a 500 carries only a stable `code`, the detail is in the server log.

    Scopes (bearer tokens, `terrasense token create --scope ...`): `upload` for
    `POST /v1/recordings`; `read` for every `GET` under `/v1`; `admin` for creating datasets,
    creating and cancelling jobs, and deletes. Scopes are independent (`admin` does not imply
    `read`). `/healthz`, `/readyz`, `/metrics` and `/openapi.yaml` need no token.

    Body limits: uploads up to `--max-upload-bytes` (default 4 GiB) with a timeout between
    body chunks; every other route 1 MiB and a 30 s request timeout. Requests that compute
    (masks, `/v1/segment`, routes) wait for one of a few slots per kind (`--max-inference-requests`,
    `--max-route-requests`) within that timeout, and each token may send `--token-rate` of
    them per second after a burst of `--token-burst` (past it, 429 `rate-limited` with
    `Retry-After`).
servers:
  - url: http://127.0.0.1:8080
security:
  - bearer: []
paths:
  /healthz:
    get:
      summary: The process is up.
      security: []
      responses:
        "200":
          description: Up.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Health" }
  /readyz:
    get:
      summary: The database answers.
      security: []
      responses:
        "200":
          description: Ready.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Health" }
        "503": { $ref: "#/components/responses/Problem" }
  /metrics:
    get:
      summary: Prometheus metrics (text format 0.0.4).
      description: |
        `terrasense_http_requests_total{method,route,status}`,
        `terrasense_http_request_duration_seconds{route}` (histogram),
        `terrasense_jobs{state}` and `terrasense_jobs_by_kind{kind,state}` (queue depth, read
        from the store at each scrape), `terrasense_job_duration_seconds{kind}` (histogram, jobs
        finished by this process), and `process_*` (resident memory, open file descriptors, CPU
        time, threads; Linux). Routes are templates such as `/v1/recordings/{id}` (`unmatched`
        otherwise); methods outside the standard seven are `other`.
      security: []
      responses:
        "200":
          description: The metrics.
          content:
            text/plain:
              schema: { type: string }
  /openapi.yaml:
    get:
      summary: This document.
      security: []
      responses:
        "200":
          description: The OpenAPI document.
          content:
            application/yaml:
              schema: { type: object, description: this document }
  /:
    get:
      summary: The dashboard's page (docs/dashboard.md); its `#/...` fragment chooses the view.
      description: |
        The service's own web pages, compiled into the binary. They need no token; the `/v1`
        calls they make carry the tab's token when the service asks for one (`GET /v1/auth`).
      security: []
      responses:
        "200":
          description: The page.
          content:
            text/html:
              schema: { type: string }
  /dashboard/{file}:
    get:
      summary: One of the dashboard's embedded files (its scripts and style sheet).
      security: []
      parameters:
        - { name: file, in: path, required: true, schema: { type: string }, description: "a file name such as app.js or style.css" }
      responses:
        "200":
          description: The file.
          content:
            text/html:
              schema: { type: string }
            text/css:
              schema: { type: string }
            text/javascript:
              schema: { type: string }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/recordings:
    post:
      summary: Upload a recording bundle or a ROS 2 bag (scope upload).
      description: |
        The body is a bundle archive (contract §2), a ROS 2 bag as one MCAP file, or an
        archived rosbag2 folder (docs/rosbag.md), streamed to disk while hashed. A bag is read
        into the bundle it stands for (the query parameters choose its topics and frames) and
        then treated as that bundle. It is
        unpacked safely (absolute paths, `..`, links and special files are rejected; entry
        count and unpacked size are capped), validated, and stored: every bundle file as a
        blob, the metadata in one transaction. A rejected upload leaves nothing behind.
        The same archive (same SHA-256) again returns the stored recording with 200.

        `clips` and `frames` count those kept: a frame is kept when its timestamp lies in
        [first pose, last pose]; a 0.5 s clip when its whole span [t_start, t_end) does
        (t_start >= first pose and t_end <= last pose). The others are counted in `skipped`.
      parameters:
        - { name: image_topic, in: query, schema: { type: string }, description: "Bags: the image topic (default: the only CompressedImage or Image topic)." }
        - { name: camera_info_topic, in: query, schema: { type: string }, description: "Bags: the CameraInfo topic (default: the only one)." }
        - { name: audio_topic, in: query, schema: { type: string }, description: "Bags: the AudioDataStamped or AudioData topic (default: the only one)." }
        - { name: audio_info_topic, in: query, schema: { type: string }, description: "Bags: the AudioInfo topic (default: the only one)." }
        - { name: world_frame, in: query, schema: { type: string }, description: "Bags: the world frame (default map, else odom)." }
        - { name: base_frame, in: query, schema: { type: string }, description: "Bags: the robot frame (default base_link)." }
        - { name: robot_id, in: query, schema: { type: string }, description: "Bags: the robot id (default the bag's file name)." }
        - { name: footprint_radius_m, in: query, schema: { type: number }, description: "Bags: robot.footprint_radius_m." }
        - { name: audio_contact_point, in: query, schema: { type: string }, description: "Bags: robot.audio_contact_point as x,y." }
        - { name: dataset_id, in: query, schema: { type: string }, description: "The trained dataset the drive comes to (beyond the contract): a new recording starts an `adapt` job on it when the dataset has a segmentation model and `auto_adapt` is on; its id is `adapt_job_id`. An unknown dataset is a 422 (`unknown-dataset`) and nothing is stored." }
      requestBody:
        required: true
        content:
          application/x-tar:
            schema: { type: string, format: binary }
          application/gzip:
            schema: { type: string, format: binary, description: a gzip-compressed tar }
          application/zip:
            schema: { type: string, format: binary }
          application/x-mcap:
            schema: { type: string, format: binary, description: one MCAP file of a rosbag2 bag }
      responses:
        "201":
          description: Stored and validated.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Recording" }
        "200":
          description: This archive was stored before; the stored recording.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Recording" }
        "400":
          description: |
            The archive is unreadable (`archive-unreadable`: truncated, corrupt, not the
            declared format), holds an unsafe entry (`unsafe-archive-entry`, `file` names it),
            a duplicate entry (`duplicate-archive-entry`), or the body is empty or broken off.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "408": { $ref: "#/components/responses/Problem" }
        "413":
          description: |
            The body exceeds `--max-upload-bytes` (`payload-too-large`), or the archive
            unpacks to more entries or bytes than allowed (`unpacked-too-large`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "415":
          description: |
            Content-Type is not one of the three archive types or application/x-mcap, or does not match the body's
            magic bytes (`unsupported-media-type`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "422":
          description: |
            The bundle breaks the contract: `missing-file`, `invalid-manifest` (`field` is the
            manifest field, `line` for a JSON syntax error), `invalid-audio`,
            `invalid-frames-index`, `invalid-image`, `invalid-poses` (`line` of poses.tum),
            `invalid-text-file`, `time-spans-disjoint`, `no-bev`. `file` is the bundle file.
            A bag that does not read: `bag-topic-ambiguous`, `bag-topic-missing`,
            `bag-topic-not-found` (`field` is the query parameter), `bag-sample-format`,
            `bag-audio`, `bag-camera-model`, `bag-image`, `bag-transforms`, `bag-corrupt`,
            `bag-message-undecodable`, `bag-message-encoding`, `bag-parameter`,
            `bag-no-mcap-file`; `detail` lists the candidates the bag has (docs/rosbag.md).
            `unknown-dataset` (`field` dataset_id): no such dataset.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "500": { $ref: "#/components/responses/Problem" }
        "507":
          description: |
            The service's disk is full (`storage-full`): nothing of the upload was stored;
            retry once space is free.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
    get:
      summary: List recordings in upload order (scope read).
      parameters:
        - { $ref: "#/components/parameters/Limit" }
        - { $ref: "#/components/parameters/Cursor" }
      responses:
        "200":
          description: A page.
          content:
            application/json:
              schema:
                type: object
                required: [items, next]
                properties:
                  items:
                    type: array
                    items: { $ref: "#/components/schemas/Recording" }
                  next: { type: [string, "null"], description: cursor of the next page }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
  /v1/uploads:
    options:
      summary: tus discovery (no token needed).
      description: The protocol version, the extensions and the largest upload this service takes.
      security: []
      responses:
        "204":
          description: What this server speaks.
          headers:
            Tus-Resumable: { schema: { type: string, const: "1.0.0" } }
            Tus-Version: { schema: { type: string } }
            Tus-Extension: { schema: { type: string }, description: "creation,termination,checksum" }
            Tus-Checksum-Algorithm: { schema: { type: string }, description: sha256 }
            Tus-Max-Size: { schema: { type: integer } }
    post:
      summary: Create a resumable upload, tus 1.0.0 creation (scope upload).
      description: |
        A bundle or bag sent in pieces that survives dropped links and restarts of the service
        (docs/api.md, "Resumable uploads"). `Upload-Metadata` gives `content_type` (one of the
        types `POST /v1/recordings` takes), optionally `query` (its query string, for a bag)
        and `filename` (its Content-Disposition file name), each base64-encoded, and is checked
        here, before any byte is sent. Then `PATCH` appends, `HEAD` tells the offset to resume
        from, and the last byte ingests the body exactly as `POST /v1/recordings` would. An
        upload idle for 24 h (`--upload-expiry-seconds`) expires with its partial body.
      parameters:
        - { $ref: "#/components/parameters/TusResumable" }
        - { name: Upload-Length, in: header, required: true, schema: { type: integer, minimum: 1 }, description: The body's total length, bytes. }
        - { name: Upload-Metadata, in: header, required: true, schema: { type: string }, description: "`content_type <base64>`, optionally `,query <base64>` (the query string `POST /v1/recordings` would take, `dataset_id` included) and `,filename <base64>`." }
      responses:
        "201":
          description: Created; `Location` is `/v1/uploads/{id}`.
          headers:
            Location: { schema: { type: string } }
            Tus-Resumable: { schema: { type: string } }
            Upload-Offset: { schema: { type: integer } }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Upload" }
        "400":
          description: |
            A header that does not parse (`invalid-header`, `field` names it), no `content_type`
            in the metadata, `Upload-Defer-Length`, or a `query` `POST /v1/recordings` would
            refuse (`invalid-query`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "412": { $ref: "#/components/responses/TusVersion" }
        "413":
          description: "`Upload-Length` exceeds `--max-upload-bytes` (`payload-too-large`)."
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "415":
          description: The metadata's `content_type` is not one `POST /v1/recordings` takes.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "422":
          description: The metadata's `query` names a `dataset_id` that does not exist (`unknown-dataset`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "500": { $ref: "#/components/responses/Problem" }
        "507": { $ref: "#/components/responses/Problem" }
  /v1/uploads/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    head:
      summary: The offset to resume from, tus core (scope upload).
      parameters:
        - { $ref: "#/components/parameters/TusResumable" }
      responses:
        "200":
          description: The durable offset and the length.
          headers:
            Upload-Offset: { schema: { type: integer } }
            Upload-Length: { schema: { type: integer } }
            Tus-Resumable: { schema: { type: string } }
        "400": { description: "A header that does not parse (no body: HEAD)." }
        "401": { description: "No or an unknown bearer token (no body: HEAD)." }
        "403": { description: "The token lacks the upload scope (no body: HEAD)." }
        "404": { description: "No such upload, or it expired or was terminated (no body: HEAD)." }
        "412": { description: "No or another Tus-Resumable (no body: HEAD)." }
        "500": { description: "An internal error (no body: HEAD)." }
    patch:
      summary: Append to an upload at Upload-Offset, tus core and checksum (scope upload).
      description: |
        Appends the body at `Upload-Offset`, which must be the upload's offset. Bytes that
        arrive before a dropped connection are kept (resume from `HEAD`), unless the request
        carried `Upload-Checksum: sha256 <base64>`, which they then fail. The last byte
        ingests the body as `POST /v1/recordings` would before the 204; `GET` tells the
        outcome.
      parameters:
        - { $ref: "#/components/parameters/TusResumable" }
        - { name: Upload-Offset, in: header, required: true, schema: { type: integer, minimum: 0 } }
        - { name: Upload-Checksum, in: header, required: false, schema: { type: string }, description: "`sha256 <base64 digest of this body>`." }
      requestBody:
        required: true
        content:
          application/offset+octet-stream:
            schema: { type: string, format: binary }
      responses:
        "204":
          description: Appended; `Upload-Offset` is the new offset.
          headers:
            Upload-Offset: { schema: { type: integer } }
            Tus-Resumable: { schema: { type: string } }
        "400":
          description: |
            A header that does not parse (`invalid-header`), a checksum algorithm other than
            sha256 (`checksum-algorithm`), or the body broke off (`upload-interrupted`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "408": { $ref: "#/components/responses/Problem" }
        "409":
          description: |
            `Upload-Offset` is not the upload's offset (`offset-mismatch`: HEAD and resume),
            another PATCH of it is still being written (`upload-busy`), or it is complete
            (`upload-complete`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "412": { $ref: "#/components/responses/TusVersion" }
        "413":
          description: The body runs past `Upload-Length` (nothing of it is kept).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "460":
          description: The body does not match its `Upload-Checksum` (`checksum-mismatch`); nothing of it is kept.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "500": { $ref: "#/components/responses/Problem" }
        "507": { $ref: "#/components/responses/Problem" }
    delete:
      summary: Terminate an upload, tus termination (scope upload).
      description: The upload and its partial body are removed; a recording it stored stays.
      parameters:
        - { $ref: "#/components/parameters/TusResumable" }
      responses:
        "204": { description: Terminated. }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "409":
          description: The complete body is being ingested (`upload-ingesting`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "412": { $ref: "#/components/responses/TusVersion" }
        "500": { $ref: "#/components/responses/Problem" }
    get:
      summary: An upload's state and, once ingested, its outcome (scope upload).
      responses:
        "200":
          description: Receiving (with the offset), stored (with the recording) or rejected (with the problem).
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Upload" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/recordings/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: A recording's metadata (scope read).
      responses:
        "200":
          description: The recording.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Recording" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
    delete:
      summary: Delete a recording and its blobs not shared with another (scope admin).
      responses:
        "204": { description: Deleted. }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "409":
          description: A dataset uses the recording (`recording-in-use`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
  /v1/recordings/{id}/frames:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: Every camera frame's index and timestamp, in index order (scope read).
      description: >
        Frames outside the trajectory's time span are listed too (their BEV views are a 422
        `frame-skipped`). A time scrubber's source: a drive has a few thousand frames.
      responses:
        "200":
          description: The frames.
          content:
            application/json:
              schema:
                type: object
                required: [items]
                properties:
                  items:
                    type: array
                    items:
                      type: object
                      required: [index, timestamp]
                      properties:
                        index: { type: integer, minimum: 0, description: the frame's 0-based row in frames.csv }
                        timestamp: { type: number, description: the middle of its exposure, seconds }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/recordings/{id}/trajectory:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: The robot's path in world, for drawing it on a map (scope read).
      description: >
        `base_link`'s position at the trajectory's poses (`t`, `x`, `y`, metres in `world`),
        evenly thinned to at most 2000 poses, the first and the last always kept.
      responses:
        "200":
          description: The path.
          content:
            application/json:
              schema:
                type: object
                required: [items]
                properties:
                  items:
                    type: array
                    items:
                      type: object
                      required: [t, x, y]
                      properties:
                        t: { type: number }
                        x: { type: number }
                        y: { type: number }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/recordings/{id}/frames/{index}/image:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
      - { name: index, in: path, required: true, description: The frame's 0-based row in frames.csv., schema: { type: integer, minimum: 0 } }
    get:
      summary: A camera frame as uploaded, JPEG or PNG (scope read).
      responses:
        "200":
          description: The camera image.
          content:
            image/jpeg: {}
            image/png: {}
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/recordings/{id}/clips/{index}/audio.wav:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
      - { name: index, in: path, required: true, description: The clip's 0-based index by the contract's clip rule., schema: { type: integer, minimum: 0 } }
    get:
      summary: A clip's sound as a WAV file (scope read).
      description: >
        The mono mix the method hears (the mean of the channels), 16-bit PCM at the
        recording's sample rate, `clip_seconds` long.
      parameters:
        - { name: clip_seconds, in: query, required: false, schema: { type: number, default: 0.5, minimum: 0.05, maximum: 10 } }
      responses:
        "200":
          description: The clip's audio.
          content:
            audio/wav: {}
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "422": { $ref: "#/components/responses/Problem" }
  /v1/recordings/{id}/frames/{index}/bev.png:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
      - { name: index, in: path, required: true, description: The frame's 0-based row in frames.csv., schema: { type: integer, minimum: 0 } }
    get:
      summary: A frame warped into the recording's BEV grid, as an RGB PNG (scope read).
      description: >
        Row 0 is the far edge, column 0 the robot's left (the contract's BEV grid); cells the
        frame does not see are black. With `overlay=path`, the robot path's cells are tinted by
        the clip heard there (clips of `clip_seconds`).
      parameters:
        - { name: overlay, in: query, required: false, schema: { type: string, enum: [path] } }
        - { name: clip_seconds, in: query, required: false, schema: { type: number, default: 0.5, minimum: 0.05, maximum: 10 } }
      responses:
        "200":
          description: The BEV image.
          content:
            image/png: {}
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "422": { $ref: "#/components/responses/Problem" }
  /v1/recordings/{id}/clips/{index}/spectrogram.png:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
      - { name: index, in: path, required: true, description: The clip's 0-based index by the contract's clip rule., schema: { type: integer, minimum: 0 } }
    get:
      summary: A clip's log-power spectrogram as a PNG (scope read).
      description: >
        Time to the right, low frequencies at the bottom, color-mapped over the clip's own range;
        the default STFT (Hann, n_fft 1024, hop 512 at 44.1 kHz: 513 x 42 for a 0.5 s clip).
      parameters:
        - { name: clip_seconds, in: query, required: false, schema: { type: number, default: 0.5, minimum: 0.05, maximum: 10 } }
      responses:
        "200":
          description: The spectrogram image.
          content:
            image/png: {}
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "422": { $ref: "#/components/responses/Problem" }
  /v1/recordings/{id}/clips/{index}/patch.png:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
      - { name: index, in: path, required: true, description: The clip's 0-based index by the contract's clip rule., schema: { type: integer, minimum: 0 } }
    get:
      summary: A clip's terrain patch, the ground under the wheel, as an RGB PNG (scope read).
      description: >
        The square of ground under the clip's contact point (`patch_side_m`, 1 m by default,
        as preprocessing cuts it), cut from the bird's-eye view
        of the frame that saw it best before the wheel got there (fully visible, nearest the
        camera): the patch preprocessing cuts, computed from the recording's files. A clip
        outside the trajectory, or whose ground no earlier frame saw whole, has none (422
        `no-patch`); `GET /v1/clusterings/{id}/points` says which have one.
      parameters:
        - { name: clip_seconds, in: query, required: false, schema: { type: number, default: 0.5, minimum: 0.05, maximum: 10 } }
        - { name: patch_side_m, in: query, required: false, description: "Side of the square, metres (`GET /v1/clusterings/{id}/points` gives the clustering's).", schema: { type: number, default: 1, minimum: 0.1, maximum: 5 } }
      responses:
        "200":
          description: The patch, one pixel per BEV cell.
          content:
            image/png: {}
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "422": { $ref: "#/components/responses/Problem" }
  /v1/datasets:
    post:
      summary: Create a dataset (scope admin).
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/CreateDataset" }
      responses:
        "201":
          description: Created.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Created" }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "415": { $ref: "#/components/responses/Problem" }
        "422":
          description: |
            A field is invalid (`invalid-dataset`, `field` names it) or a recording does not
            exist (`unknown-recording`, `field` is `recording_ids[i]`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
    get:
      summary: List datasets in creation order (scope read).
      parameters:
        - { $ref: "#/components/parameters/Limit" }
        - { $ref: "#/components/parameters/Cursor" }
      responses:
        "200":
          description: A page.
          content:
            application/json:
              schema:
                type: object
                required: [items, next]
                properties:
                  items:
                    type: array
                    items: { $ref: "#/components/schemas/Dataset" }
                  next: { type: [string, "null"] }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
  /v1/datasets/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: A dataset (scope read).
      responses:
        "200":
          description: The dataset.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Dataset" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
    patch:
      summary: Changes a dataset's settings (scope admin); its recordings and K stay.
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [auto_adapt]
              additionalProperties: false
              properties:
                auto_adapt: { type: boolean, description: "Whether recordings uploaded with `?dataset_id=` start an `adapt` job." }
      responses:
        "200":
          description: The dataset with its new settings.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Dataset" }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422": { $ref: "#/components/responses/Problem" }
  /v1/jobs:
    post:
      summary: Enqueue a job (scope admin).
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/CreateJob" }
      responses:
        "202":
          description: Queued.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Created" }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422":
          description: Unknown kind (`unknown-job-kind`), bad params, or an unknown dataset.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
    get:
      summary: List jobs, newest first, filtered (scope read).
      parameters:
        - { name: status, in: query, schema: { $ref: "#/components/schemas/JobStatus" } }
        - { name: kind, in: query, schema: { type: string } }
        - { name: dataset_id, in: query, schema: { type: string } }
        - { name: parent_id, in: query, schema: { type: string } }
        - { $ref: "#/components/parameters/Limit" }
        - { name: after, in: query, description: the `next` of the previous page, schema: { type: string } }
      responses:
        "200":
          description: A page.
          content:
            application/json:
              schema:
                type: object
                required: [jobs, next]
                properties:
                  jobs:
                    type: array
                    items: { $ref: "#/components/schemas/Job" }
                  next: { type: [string, "null"] }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
  /v1/jobs/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: A job (scope read).
      responses:
        "200":
          description: The job.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Job" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/jobs/{id}/cancel:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    post:
      summary: Cancel a queued (at once) or running (cooperatively) job (scope admin).
      responses:
        "200":
          description: Cancelled (it was queued).
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Job" }
        "202":
          description: Cancellation requested (it is running).
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Job" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "409":
          description: The job has already finished (`job-finished`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
  /v1/jobs/{id}/events:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: Server-Sent Events of a job's state and progress (scope read).
      description: "`event: job`, data a Job document, each time state or progress changes; the stream ends after the final state."
      responses:
        "200":
          description: The event stream.
          content:
            text/event-stream:
              schema:
                description: One event (the stream is a sequence of them).
                type: object
                required: [event, data]
                properties:
                  event: { const: job }
                  data: { type: string, description: "the Job document, as JSON" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/maps:
    get:
      summary: List maps in creation order (scope read).
      parameters:
        - { $ref: "#/components/parameters/Limit" }
        - { $ref: "#/components/parameters/Cursor" }
      responses:
        "200":
          description: A page.
          content:
            application/json:
              schema:
                type: object
                required: [items, next]
                properties:
                  items:
                    type: array
                    items: { $ref: "#/components/schemas/Map" }
                  next: { type: [string, "null"] }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
  /v1/maps/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: A fused terrain map's georeference and lineage (scope read).
      description: >
        nav2 style: `origin` is the world position of the lower-left corner of the lower-left
        cell; `resolution` is the cell side in metres. `classes` is the legend of
        `color.png`: each class's color and the name its clustering gave it.
      responses:
        "200":
          description: The map.
          content:
            application/json:
              schema:
                allOf:
                  - { $ref: "#/components/schemas/Map" }
                  - type: object
                    required: [classes, unknown_color]
                    properties:
                      classes:
                        type: array
                        items:
                          type: object
                          required: [index, name, color]
                          properties:
                            index: { type: integer, minimum: 0 }
                            name: { type: [string, "null"] }
                            color: { type: string, pattern: "^#[0-9a-f]{6}$" }
                      unknown_color: { type: string, pattern: "^#[0-9a-f]{6}$" }
                      clustering_id: { type: [string, "null"], description: the clustering whose classes these are }
                      costs:
                        type: [object, "null"]
                        description: "the traversal costs set for that clustering's clusters (`PUT /v1/clusterings/{id}/costs`), `null` until set"
                        additionalProperties: { type: [number, "null"] }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/maps/{id}/classes.png:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: The map raster, 8-bit grey, each cell its cluster index, 255 unknown (scope read).
      description: >
        Row 0 at the top (largest y). The centre of cell (row i, column j) lies at
        x = origin_x + (j + 0.5)·r, y = origin_y + (H − i − 0.5)·r.
      responses:
        "200":
          description: The class raster.
          content:
            image/png: {}
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/maps/{id}/confidence.png:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: How sure the map is of each cell, 8-bit grey (scope read).
      description: >
        Same size and orientation as `classes.png`. A cell's value / 255 is the winning class's
        share of its weighted votes (its posterior under Bayes fusion); 0 where unknown. Low
        where frames disagree: boundaries blurred by pose noise, terrain the net is unsure of.
      responses:
        "200":
          description: The confidence raster.
          content:
            image/png: {}
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/maps/{id}/observations.png:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: How many BEV pixels voted for each cell, 16-bit grey (scope read).
      description: Same size and orientation as `classes.png`; saturates at 65535; 0 where unknown.
      responses:
        "200":
          description: The observation counts.
          content:
            image/png: {}
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/maps/{id}/color.png:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: The map in color for people, one pixel per cell (scope read).
      description: A fixed color per class index (docs/mapping.md), unknown cells grey (128).
      responses:
        "200":
          description: The color map.
          content:
            image/png: {}
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/maps/{id}/nav2.yaml:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: The nav2 map_server YAML of the map's cost raster (scope read).
      description: >
        `image`, `mode`, `resolution`, `origin: [x, y, 0.0]`, `negate: 0`,
        `occupied_thresh: 0.65`, `free_thresh: 0.196`; goes with `nav2.pgm` fetched with the
        same `mode`.
      parameters:
        - { name: mode, in: query, required: false, schema: { type: string, enum: [scale, trinary], default: scale } }
        - { name: image, in: query, required: false, description: The PGM's file name written into the YAML., schema: { type: string, default: nav2.pgm, pattern: "^[A-Za-z0-9_-][A-Za-z0-9._-]*$" } }
      responses:
        "200":
          description: The YAML.
          content:
            application/yaml: {}
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "422": { $ref: "#/components/responses/Problem" }
  /v1/maps/{id}/nav2.pgm:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: The map's cost raster as a binary PGM (P5) for nav2 map_server (scope read).
      description: >
        `costs` as in `POST /v1/routes`, written `KEY:COST,...` with `null` for impassable,
        e.g. `costs=0:1,1:5,2:null,unknown:10`. `mode=scale`: the cheapest class 254 (free),
        the others linearly from 204 to 90 (nav2 1 to 99) by relative cost, impassable 0
        (lethal), unknown 205. `mode=trinary`: every passable class 254, impassable 0,
        unknown 205 (nav2's unknown). See docs/mapping.md.
      parameters:
        - { name: costs, in: query, required: false, schema: { type: string } }
        - { name: mode, in: query, required: false, schema: { type: string, enum: [scale, trinary], default: scale } }
      responses:
        "200":
          description: The PGM, row 0 at the top.
          content:
            image/x-portable-graymap: {}
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "422":
          description: A bad cost key or value (`invalid-cost`, `field` is `costs.<key>`) or a bad `mode`.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
  /v1/routes:
    post:
      summary: An optimal terrain-aware route on a map (scope read).
      description: >
        Optimal over 8-connected moves between cell centres, a move costing its length in
        metres times the mean of the two cells' costs (A* with an admissible heuristic). The
        path runs from the centre of the cell holding `start` to the centre of the cell holding
        `goal`, in world metres. `Accept: application/geo+json` answers a GeoJSON Feature
        (LineString in the local `world` frame, not WGS84; properties `length_m`, `cost`,
        `frame`, `map_id`); `?render=png` answers the color map with the route drawn
        (magenta, white square at the start, black at the goal).
      parameters:
        - { name: render, in: query, required: false, schema: { type: string, enum: [png] } }
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/RouteRequest" }
      responses:
        "200":
          description: The route.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Route" }
            application/geo+json:
              schema: { type: object }
            image/png: {}
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404":
          description: No map with `map_id` (`not-found`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "415": { $ref: "#/components/responses/Problem" }
        "422":
          description: >
            No path exists, or an end lies on an impassable cell (`no-path`); an end lies off
            the map (`off-map`, `field` is `start` or `goal`); a cost key is not a class index
            of the map, a class name or `unknown`, or a cost is negative (`invalid-cost`,
            `field` is `costs.<key>`); `"costs": "auto"` on a map whose clustering measured no
            roughness (`no-roughness`, `field` is `costs`); the map has more cells than the service plans on
            (`map-too-large`, `field` is `map_id`; `--max-route-cells`, 25 million by default).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "429": { $ref: "#/components/responses/RateLimited" }

  /v1/audio-models:
    get:
      summary: Audio model versions, oldest first (scope read).
      parameters:
        - $ref: "#/components/parameters/Limit"
        - $ref: "#/components/parameters/Cursor"
        - { name: dataset_id, in: query, schema: { type: string } }
      responses:
        "200":
          description: A page of versions (without curves).
          content:
            application/json:
              schema:
                type: object
                properties:
                  items: { type: array, items: { $ref: "#/components/schemas/ModelVersion" } }
                  next: { type: [string, "null"] }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
  /v1/audio-models/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: An audio model version with its training curve (scope read).
      responses:
        "200":
          description: The version.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ModelVersion" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/clusterings:
    get:
      summary: Clusterings, oldest first (scope read).
      parameters:
        - $ref: "#/components/parameters/Limit"
        - $ref: "#/components/parameters/Cursor"
        - { name: dataset_id, in: query, schema: { type: string } }
      responses:
        "200":
          description: A page of clusterings.
          content:
            application/json:
              schema:
                type: object
                properties:
                  items: { type: array, items: { $ref: "#/components/schemas/Clustering" } }
                  next: { type: [string, "null"] }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
  /v1/clusterings/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: A clustering with its names and cluster sizes (scope read).
      responses:
        "200":
          description: The clustering.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Clustering" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/clusterings/{id}/assignments:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: The cluster of every kept clip of the clustering's dataset (contract; scope read).
      parameters:
        - { name: recording_id, in: query, description: Only this recording's clips., schema: { type: string } }
      responses:
        "200":
          description: Clips in dataset order of recordings, then clip order.
          content:
            application/json:
              schema:
                type: array
                items:
                  type: object
                  required: [recording_id, clip_index, t_start, t_end, cluster]
                  properties:
                    recording_id: { type: string }
                    clip_index: { type: integer }
                    t_start: { type: number }
                    t_end: { type: number }
                    cluster: { type: integer, minimum: 0 }
                    confidence:
                      type: number
                      minimum: 0
                      maximum: 1
                      description: >-
                        How clearly the clip belongs to its cluster (k-means: the relative
                        margin between the nearest two centroids; mixture: the posterior).
                        Absent in clusterings made before it was recorded.
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/clusterings/{id}/names:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    put:
      summary: Names the clusters (scope admin); names then address classes wherever an index does.
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [names]
              properties:
                names:
                  type: array
                  description: Exactly K entries; `null` leaves a cluster unnamed. Names are distinct, not numbers, not `unknown`.
                  items: { type: [string, "null"] }
      responses:
        "200":
          description: The clustering with its new names.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Clustering" }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422": { $ref: "#/components/responses/Problem" }
  /v1/clusterings/{id}/costs:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    put:
      summary: Sets the clusters' traversal costs (scope admin), the human step beside names.
      description: >
        `costs` as in `POST /v1/routes` (a cluster index, a cluster name or `unknown`; `null`
        is impassable), stored keyed by index and returned as the clustering's `costs`.
        Clients (the dashboard's map page) start their route costs from them; a route request
        that names no cost still gets the contract's defaults. A later call replaces them.
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [costs]
              additionalProperties: false
              properties:
                costs:
                  type: object
                  additionalProperties: { type: [number, "null"], minimum: 0 }
      responses:
        "200":
          description: The clustering with its new costs.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Clustering" }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422": { $ref: "#/components/responses/Problem" }
  /v1/clusterings/{id}/scatter.png:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: A 2-D PCA scatter of the clip embeddings colored by cluster (scope read).
      responses:
        "200":
          description: PNG, 640 x 640.
          content:
            image/png:
              schema: { type: string, format: binary }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/clusterings/{id}/points:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: The embedding scatter as data, for an interactive plot (scope read).
      description: >
        Each clip's audio embedding on the first two principal components of the clustering's
        embeddings (the projection `scatter.png` draws), with its recording, clip index and
        cluster, in the order of `.../assignments`. At most `limit` points: more clips are
        thinned evenly (`total` counts them all). `patch` says whether
        `GET /v1/recordings/{id}/clips/{index}/patch.png?clip_seconds=&patch_side_m=` has a
        patch for the clip; `clip_seconds` is the clip length of the clustering's dataset and
        `patch_side_m` the patch side its audio model was prepared with.
      parameters:
        - { name: limit, in: query, required: false, schema: { type: integer, minimum: 1, maximum: 20000, default: 5000 } }
      responses:
        "200":
          description: The points.
          content:
            application/json:
              schema:
                type: object
                required: [clustering_id, total, clip_seconds, patch_side_m, items]
                properties:
                  clustering_id: { type: string }
                  total: { type: integer, minimum: 0 }
                  clip_seconds: { type: number }
                  patch_side_m: { type: number }
                  items:
                    type: array
                    items:
                      type: object
                      required: [recording_id, clip_index, cluster, x, y, patch]
                      properties:
                        recording_id: { type: string }
                        clip_index: { type: integer, minimum: 0 }
                        cluster: { type: integer, minimum: 0 }
                        x: { type: number, description: first principal component }
                        y: { type: number, description: second principal component }
                        patch: { type: boolean }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/segmentation-models:
    get:
      summary: Segmentation model versions, oldest first (scope read).
      parameters:
        - $ref: "#/components/parameters/Limit"
        - $ref: "#/components/parameters/Cursor"
        - { name: dataset_id, in: query, schema: { type: string } }
      responses:
        "200":
          description: A page of versions (without curves).
          content:
            application/json:
              schema:
                type: object
                properties:
                  items: { type: array, items: { $ref: "#/components/schemas/ModelVersion" } }
                  next: { type: [string, "null"] }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
  /v1/segmentation-models/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: A segmentation model version with its lineage and training curve (scope read).
      responses:
        "200":
          description: The version.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ModelVersion" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/segmentation-models/{id}/masks:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: The predicted mask of a stored recording's frame (contract; scope read).
      description: >
        Any stored recording, also one outside the model's dataset, and any frame (no pose is
        needed). `format=classes` (default): 8-bit grey, W x H of the recording's BEV grid,
        each pixel the cluster index, 255 where the frame does not see the ground.
        `format=color`: the classes' colors (the maps' palette, `colors` of the clustering)
        blended over the BEV image. `format=confidence`:
        8-bit grey max softmax (255 = 1.0), 0 where unseen.
      parameters:
        - { name: recording_id, in: query, required: true, schema: { type: string } }
        - { name: frame_index, in: query, required: true, schema: { type: integer, minimum: 0 } }
        - { name: format, in: query, schema: { type: string, enum: [classes, color, confidence], default: classes } }
      responses:
        "200":
          description: PNG.
          content:
            image/png:
              schema: { type: string, format: binary }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "422": { $ref: "#/components/responses/Problem" }
        "429": { $ref: "#/components/responses/RateLimited" }

  /v1/segment:
    post:
      summary: Segments an image sent with its camera calibration (scope read).
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [model_id, image, camera]
              properties:
                model_id: { type: string, description: A segmentation model version. }
                image: { type: string, format: binary, description: "PNG or JPEG of the camera's width x height (16 MiB at most)." }
                camera: { type: string, description: "JSON: the manifest's camera block (contract §2)." }
                bev: { type: string, description: "JSON: the manifest's bev block; derived from the camera when absent." }
                format: { type: string, enum: [classes, color, confidence], default: classes }
      responses:
        "200":
          description: PNG as for the masks call, in the BEV grid given or derived.
          content:
            image/png:
              schema: { type: string, format: binary }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
        "413": { $ref: "#/components/responses/Problem" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422": { $ref: "#/components/responses/Problem" }
        "429": { $ref: "#/components/responses/RateLimited" }

  /v1/tokens:
    post:
      summary: Create an API token (scope admin); its secret is in this answer only.
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              required: [scopes]
              properties:
                scopes:
                  type: array
                  items: { type: string, enum: [upload, read, admin] }
                expires_in_days: { type: integer, minimum: 1, maximum: 36500 }
      responses:
        "201":
          description: Created.
          content:
            application/json:
              schema:
                type: object
                required: [id, token, scopes, expires_at]
                properties:
                  id: { type: string }
                  token: { type: string }
                  scopes: { type: array, items: { type: string } }
                  expires_at: { type: [string, "null"], format: date-time }
        "400": { $ref: "#/components/responses/Problem" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "415": { $ref: "#/components/responses/Problem" }
        "422":
          description: An unknown scope, no scope, or `expires_in_days` out of range (`invalid-token-request`, `field` names it).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
    get:
      summary: List the API tokens, oldest first (scope admin); never their secrets.
      responses:
        "200":
          description: Every token.
          content:
            application/json:
              schema:
                type: object
                required: [items]
                properties:
                  items:
                    type: array
                    items: { $ref: "#/components/schemas/TokenInfo" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
  /v1/tokens/{id}:
    delete:
      summary: Revoke a token (scope admin); it is refused with 401 from the next request on.
      parameters:
        - { name: id, in: path, required: true, schema: { type: string } }
      responses:
        "204": { description: Revoked (again, when it already was; the first time is kept). }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/Problem" }
  /v1/auth:
    get:
      summary: Whether the service asks for a token, and what the presented one may do (no token needed).
      description: |
        For clients such as the dashboard: ask for a token before the first call fails, and
        hide what the token's scopes do not allow. An invalid token is reported here, not
        refused.
      security: []
      responses:
        "200":
          description: The auth mode and the token's standing.
          content:
            application/json:
              schema:
                type: object
                required: [auth, token, scopes]
                properties:
                  auth: { type: string, enum: ["on", "off"] }
                  token:
                    type: string
                    enum: [valid, invalid, absent, ignored]
                    description: "`invalid`: unknown, revoked or expired; `ignored`: auth is off."
                  scopes:
                    type: array
                    description: The token's scopes; every scope when auth is off; none without a valid token.
                    items: { type: string, enum: [upload, read, admin] }
components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
  parameters:
    Limit:
      name: limit
      in: query
      schema: { type: integer, minimum: 1, maximum: 500, default: 50 }
    Cursor:
      name: cursor
      in: query
      description: the `next` of the previous page
      schema: { type: string }
    TusResumable:
      name: Tus-Resumable
      in: header
      required: true
      description: The tus protocol version; 412 for any other.
      schema: { type: string, enum: ["1.0.0"] }
  responses:
    TusVersion:
      description: No `Tus-Resumable` header, or another version than 1.0.0 (`tus-version`).
      headers:
        Tus-Version: { schema: { type: string } }
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    Problem:
      description: A problem document.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    BadRequest:
      description: >
        A query string that does not parse or names an unknown parameter (`invalid-query`,
        `field` names the parameter where known), or a body that is not the JSON it should be
        (`malformed-json`).
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    UnsupportedMediaType:
      description: >
        The request body's `Content-Type` is not the one this operation reads
        (`unsupported-media-type`).
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    RateLimited:
      description: >
        The token's budget of requests that compute (masks, `/v1/segment`, routes) is spent
        for now (`rate-limited`, `--token-rate` per second after a burst of `--token-burst`);
        `Retry-After` says in how many seconds one more is allowed.
      headers:
        Retry-After: { schema: { type: integer, minimum: 1 } }
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    Unauthorized:
      description: No or an unknown bearer token (`unauthenticated`); sets `WWW-Authenticate`.
      headers:
        WWW-Authenticate: { schema: { type: string } }
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    Forbidden:
      description: The token lacks the route's scope (`missing-scope`).
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
  schemas:
    TokenInfo:
      type: object
      required: [id, scopes, created_at, expires_at, revoked_at]
      properties:
        id: { type: string }
        scopes: { type: array, items: { type: string } }
        created_at: { type: string, format: date-time }
        expires_at: { type: [string, "null"], format: date-time }
        revoked_at: { type: [string, "null"], format: date-time }
    Problem:
      type: object
      required: [type, title, status, detail]
      properties:
        type: { type: string, examples: ["urn:terrasense:problem:invalid-manifest"] }
        title: { type: string }
        status: { type: integer }
        detail: { type: string }
        instance: { type: string, description: "urn:terrasense:request:<x-request-id>" }
        file: { type: string, description: a path inside the uploaded bundle }
        line: { type: integer, minimum: 1 }
        field: { type: string }
        code: { type: string, description: stable code of an internal error }
    Health:
      type: object
      required: [status]
      properties:
        status: { type: string }
    Created:
      type: object
      required: [id]
      properties:
        id: { type: string }
    BevGrid:
      type: object
      required: [x_min_m, x_max_m, y_min_m, y_max_m, resolution_m]
      properties:
        x_min_m: { type: number }
        x_max_m: { type: number }
        y_min_m: { type: number }
        y_max_m: { type: number }
        resolution_m: { type: number, exclusiveMinimum: 0 }
    Upload:
      type: object
      required: [status, id, length, ingesting]
      properties:
        status: { type: string, enum: [receiving, stored, rejected] }
        offset: { type: integer, description: "bytes received (status receiving)" }
        recording: { $ref: "#/components/schemas/Recording" }
        problem: { $ref: "#/components/schemas/Problem" }
        id: { type: string }
        length: { type: integer }
        ingesting: { type: boolean, description: "the complete body is being ingested (status receiving)" }
    Recording:
      type: object
      required: [id, clips, frames, bev, skipped]
      properties:
        id: { type: string }
        clips: { type: integer, description: 0.5 s clips kept }
        frames: { type: integer, description: frames kept }
        bev: { $ref: "#/components/schemas/BevGrid" }
        skipped:
          type: object
          required: [clips, frames]
          properties:
            clips: { type: integer }
            frames: { type: integer }
        bev_source: { type: string, enum: [manifest, derived] }
        robot_id: { type: string }
        name: { type: [string, "null"] }
        sha256: { type: string, description: SHA-256 of the uploaded archive }
        size_bytes: { type: integer }
        format: { type: string, enum: [tar, tar.gz, zip] }
        summary:
          type: object
          description: the audio's format (`audio`), the time spans of audio, frames and poses (`spans`), `frames_total`, `clip_seconds`
        created_at: { type: string, format: date-time }
        class_shares:
          description: >
            Its clips by cluster in the newest clustering that assigned them (listings and
            `GET`); absent until one did.
          type: object
          required: [clustering_id, clips, classes]
          properties:
            clustering_id: { type: string }
            clips: { type: integer, minimum: 0 }
            classes:
              type: array
              items:
                type: object
                required: [cluster, name, color, clips, share]
                properties:
                  cluster: { type: integer, minimum: 0 }
                  name: { type: [string, "null"] }
                  color: { type: string, description: "#rrggbb, as in maps" }
                  clips: { type: integer, minimum: 0 }
                  share: { type: number, minimum: 0, maximum: 1 }
        adapt_job_id:
          type: string
          description: The `adapt` job a new recording uploaded with `?dataset_id=` started (in the upload's 201 only).
    CreateDataset:
      type: object
      required: [name, recording_ids]
      additionalProperties: false
      properties:
        name: { type: string, minLength: 1, maxLength: 200 }
        recording_ids: { type: array, items: { type: string }, minItems: 1, uniqueItems: true }
        num_classes:
          description: 'The terrains'' K, or "auto": chosen from the audio embeddings when the dataset is clustered (issue 17).'
          default: 5
          oneOf:
            - { type: integer, minimum: 2, maximum: 64 }
            - { type: string, enum: [auto] }
        k_criterion:
          description: 'With "num_classes": "auto", how K is chosen over K = 2..10 (clustering::k_choice).'
          type: string
          enum: [silhouette, prediction_strength]
          default: silhouette
        clip_seconds: { type: number, minimum: 0.05, maximum: 10.0, default: 0.5 }
        auto_adapt:
          type: boolean
          default: true
          description: Whether a recording uploaded with `?dataset_id=` starts an `adapt` job (issue 17).
    Dataset:
      type: object
      required: [id, name, recording_ids, num_classes, clip_seconds, created_at]
      properties:
        id: { type: string }
        name: { type: string }
        recording_ids: { type: array, items: { type: string } }
        num_classes:
          oneOf:
            - { type: integer }
            - { type: string, enum: [auto] }
        k_criterion: { type: string, enum: [silhouette, prediction_strength], description: 'Only when num_classes is "auto".' }
        clip_seconds: { type: number }
        auto_adapt: { type: boolean }
        created_at: { type: string, format: date-time }
    ModelVersion:
      type: object
      required: [id, kind, config, metrics]
      properties:
        id: { type: string }
        kind: { type: string, enum: [audio, segmentation] }
        dataset_id: { type: [string, "null"] }
        job_id: { type: [string, "null"] }
        parent_id: { type: [string, "null"], description: The version this one was fine-tuned from. }
        clustering_id: { type: [string, "null"], description: "Segmentation: the clustering whose assignments labelled it." }
        config: { type: object, description: Hyper-parameters and the preprocessing it was trained on. }
        metrics: { type: object }
        curve: { description: "The training curve (`epochs`: loss per epoch); null in listings." }
        created_at: { type: string, format: date-time }
    Clustering:
      type: object
      required: [id, num_classes, names, cluster_sizes]
      properties:
        id: { type: string }
        dataset_id: { type: [string, "null"] }
        audio_model_id: { type: [string, "null"] }
        job_id: { type: [string, "null"] }
        num_classes: { type: integer }
        names: { type: array, items: { type: [string, "null"] } }
        colors:
          type: array
          description: "`#rrggbb` of each cluster, the colors of its maps' `color.png`"
          items: { type: string, pattern: "^#[0-9a-f]{6}$" }
        costs:
          type: [object, "null"]
          description: "Traversal costs a person set (`PUT /v1/clusterings/{id}/costs`), keyed by cluster index and `unknown`; `null` until set"
          additionalProperties: { type: [number, "null"] }
        roughness:
          type: [array, "null"]
          description: >
            Each cluster's acoustic roughness, by index: the median over its clips of
            10·log10(mean(x²)) + 10·log10(κ/3) dB (x the clip's samples less their mean, κ
            their kurtosis), what `"costs": "auto"` prices routes by; `roughness_db` is `null`
            for a cluster with no measurable clip. `null` for clusterings made before
            roughness was measured.
          items:
            type: object
            required: [roughness_db, clips]
            properties:
              roughness_db: { type: [number, "null"] }
              clips: { type: integer, minimum: 0 }
        cluster_sizes: { type: array, items: { type: integer } }
        metrics: { type: object }
        created_at: { type: string, format: date-time }
    CreateJob:
      type: object
      required: [kind]
      properties:
        kind:
          type: string
          description: >
            `pipeline` runs every stage on `dataset_id` as child jobs (params: `preprocess`,
            `triplets`, `embedding`, `cluster`, `segmentation` (`train`, `net`), `map`, `force`);
            its result holds `audio_model_id`, `clustering_id`, `segmentation_model_id`,
            `map_id` and `stages` (name, kind, job_id, seconds, reused). One stage's kind:
            `preprocess`, `embed_patches`, `train_audio`, `cluster`, `train_segmentation`,
            `finetune`, `build_map`; `update` folds new recordings into a trained dataset;
            `adapt` measures a new recording's drift and updates past a threshold
            (`noop` checks that workers run). An unknown kind is a 422.
        dataset_id: { type: string }
        params:
          type: object
          description: >
            The kind's parameters. `preprocess`: `recording_id` (else every recording of
            `dataset_id`, with the dataset's `clip_seconds`), `clip_seconds` (0.5), `stft`
            (`window` hann|hamming|rectangular, `n_fft` 1024, `hop` 512, `mel_bands` null,
            `log_floor` 1e-10), `patch_side_m` (1.0), `path_sample_hz` (20). The same
            parameters on the same recording reuse the stored artifacts (`reused: true`).
            `embed_patches`: `recording_id` or the dataset as for `preprocess`, `preprocess`
            (its parameters; missing artifacts are made first), `batch_size` (32): stores the
            1280-d EfficientNet-Lite0 (ImageNet) features of every clip's terrain patch.
            `train_audio` (needs `dataset_id`): `preprocess`, `triplets` (`mechanism`
            distance_distance (the default) |nearest_different_cluster (the paper's)|random|
            cluster_cluster|cluster_distance|nearest_random,
            `count` (per epoch; one per clip with a patch), `redraw_each_epoch` (true), `seed`,
            `positive_min_gap_s` (0: a nearest-neighbour positive heard at least this long from
            its anchor), `normalize_visual` (true: patch features L2-normalised first)),
            `embedding` (`net`: `l2_normalize` true, input, channels, embedding_dim; `train`:
            epochs 100, batch_size, beta 0.5 (1 = SE), margin 1, seed, optimiser, `augment`
            (`frequency_scale` S: each training view's spectrum scaled in frequency by a factor
            from [1/S, S], `gain_db` G: its level moved by up to ±G dB; 1 and 0 turn it off),
            `reconstruct` anchors|all (anchors: SE-R's decoder reconstructs each triplet's
            anchor, every clip with a patch once an epoch; all: positives and negatives too))),
            `patch_batch_size`;
            result `audio_model_id`. `cluster`: `audio_model_id` (the dataset's newest when
            absent), `num_classes` (the dataset's K), `method` (kmeans|gaussian_mixture|spectral),
            `kmeans` (`n_runs` 100, `max_iter`, `seed`, `merge_by_look` true: k-means at K + 1 to
            K + 3, the clusters whose terrain patches look the same merged back to K), `mixture` (`components` 16 principal
            components, `n_runs` 10, `seed`), `spectral` (`scale_neighbours` [5, 7, 10, 15, 20,
            30], `max_points` 3000, `vote_neighbours` 7, `n_runs` 20, `seed`: self-tuning
            spectral clustering at each scale and their consensus);
            result `clustering_id`. `train_segmentation`: `clustering_id` (the dataset's newest),
            `train` (epochs 10, `frames_per_epoch` 400 (frames drawn per epoch; null: every
            frame), batch_size 8, lr 1e-3, poly_power 0.9, seed, augment
            (with `exposure_stops` [-2.5, 0], `white_balance` 0.2, `noise` 0.03), class_weight_c
            1.02, frozen_blocks, `self_training` (`epochs` 3, `min_confidence` 0.9, `labels`
            map|confident (map): off the path, the class of each pixel's world cell in the
            map fused from the recording's predictions, or each frame's own predictions at
            least `min_confidence` sure),
            `color_constancy` true: each recording's frames scaled per channel so that its
            ground's mean color matches the training recordings', in training and in every mask
            the model serves), `net` (`decoder_channels`, `skip_channels`, `architecture`:
            `skip_decoder` (default), `deeplabv3_plus` or `fast_scnn`, docs/segmentation.md),
            `label_share` (0.8: each cluster's most confident clips that label the path);
            result `segmentation_model_id`. `finetune` (the dataset holds the new recordings,
            or `recording_ids` names them): `segmentation_model_id`, `clustering_id` (the
            model's), `epochs` (10, the whole
            fine-tuning: no self-training epochs follow), `train`, `label_share` (0.8),
            `replay` (1: frames of the model's own dataset trained on per new frame, 0 none),
            `lr` (a tenth of the model's own learning rate);
            clips are labelled by the clustering's audio model and its clusters, the audio side
            is not retrained. `build_map`: `segmentation_model_id` (the dataset's newest),
            `recording_ids` (the dataset's when absent), `map`
            (`resolution_m` 0.05, `fusion` majority|confidence|bayes, `margin_m`, `range_weight_half_m`
            null (equal votes) or metres); result `map_id`. `update` (needs the trained
            `dataset_id`): `recording_ids` (the new recordings, required), `segmentation_model_id`
            (the dataset's newest), `clustering_id`, `epochs` (5), `label_share`, `replay`, `lr`, `map` (as
            `build_map`'s); runs `finetune` on the new recordings and `build_map` over the
            dataset's and the new ones as child jobs; result `segmentation_model_id`,
            `parent_id`, `clustering_id`, `map_id`, `recording_ids` (fused), `stages` (name, kind,
            seconds, metrics), `seconds`. `adapt` (needs the trained `dataset_id`):
            `recording_id` (required), `threshold` (0.02: the drop of mean confidence at which
            to adapt), `light_threshold` (2: the color constancy gain, either way, at which to
            adapt), `force` (false: adapt whatever the drift), `epochs` (as `update`'s); result `drift` (`reference_confidence`: the
            newest segmentation model's mean max-softmax confidence over 32 frames of each of
            the dataset's first 4 recordings, `confidence`: the same on the new recording, both
            with color constancy applied, `drop`, `threshold`, `light_change`: the largest
            gray-world gain, either way, that brings the recording to the training light,
            `light_threshold`, `frames_per_recording`),
            `adapted`, and when adapted `parent_id`, `segmentation_model_id`, `map_id` and the
            `update` child's result; `reason` when the dataset has no model yet.
        priority: { type: integer, default: 0 }
        max_attempts: { type: integer, minimum: 1, maximum: 100 }
    JobStatus:
      type: string
      enum: [queued, running, succeeded, failed, cancelled]
    Job:
      type: object
      required: [id, kind, status, progress, error, result]
      properties:
        id: { type: string }
        kind: { type: string }
        status: { $ref: "#/components/schemas/JobStatus" }
        progress: { type: number, minimum: 0, maximum: 1 }
        error: { type: [string, "null"] }
        result: {}
        stage: { type: [string, "null"] }
        message: { type: [string, "null"] }
        dataset_id: { type: [string, "null"] }
        parent_id: { type: [string, "null"] }
        params: { type: object }
        priority: { type: integer }
        attempt: { type: integer }
        max_attempts: { type: integer }
        cancel_requested: { type: boolean }
        last_error: { type: [string, "null"] }
        run_at: { type: number, description: Unix seconds }
        created_at: { type: number }
        started_at: { type: [number, "null"] }
        finished_at: { type: [number, "null"] }
        updated_at: { type: number }
    Map:
      type: object
      required: [id, resolution, origin, width, height, num_classes]
      properties:
        id: { type: string }
        resolution: { type: number, description: cell side, metres }
        origin:
          type: array
          description: world position of the lower-left corner of the lower-left cell
          items: { type: number }
          minItems: 2
          maxItems: 2
        width: { type: integer }
        height: { type: integer }
        num_classes: { type: integer }
        fusion: { type: string, enum: [majority, confidence, bayes] }
        dataset_id: { type: [string, "null"] }
        segmentation_model_id: { type: [string, "null"] }
        job_id: { type: [string, "null"] }
        metrics: { type: object, description: "`vote_stats` (frames, votes, known_cells, min/mean/max votes per cell), `margin_m`, and what the building job adds" }
        created_at: { type: string, format: date-time }
    RouteRequest:
      type: object
      required: [map_id, start, goal]
      additionalProperties: false
      properties:
        map_id: { type: string }
        start: { type: array, items: { type: number }, minItems: 2, maxItems: 2 }
        goal: { type: array, items: { type: number }, minItems: 2, maxItems: 2 }
        costs:
          description: >
            A cost per cluster index (`"0"`, `"1"`, ...; a class left out costs 1.0) or class
            name, and `"unknown"` for cells with no class (10.0 when left out); `null` is
            impassable. Or `"auto"`: each cluster priced from the acoustic roughness its
            clustering measured (`roughness` of `GET /v1/clusterings/{id}`), cost = 1 +
            (R − R_smoothest) / 10 dB, so the smoothest cluster costs exactly 1; unknown cells
            cost 10 (422 `no-roughness` when the map's clustering has no roughness).
          oneOf:
            - type: object
              additionalProperties: { type: [number, "null"], minimum: 0 }
            - type: string
              enum: [auto]
        min_confidence:
          type: number
          minimum: 0
          maximum: 1
          description: >
            Cells the map is less sure of than this (its `confidence.png`) are planned as
            unknown, at the `"unknown"` cost (422 `map-without-confidence` for a map built
            before maps kept the layer).
        inflation_m:
          type: number
          minimum: 0
          description: >
            Each known cell is planned at the costliest passable class within this many metres
            (a square window of whole cells, at most 10 cells), so the route keeps that margin
            from dearer terrain; unknown and impassable cells do not spread. `cost` is then by
            the inflated pricing. 422 `invalid-parameter` beyond 10 cells.
    Route:
      type: object
      required: [path, length_m, cost]
      properties:
        path: { type: array, items: { type: array, items: { type: number }, minItems: 2, maxItems: 2 } }
        length_m: { type: number }
        cost: { type: number }
        costs_used:
          type: object
          description: >
            The cost every class index of the map and `unknown` was planned at (`null`:
            impassable): the request's, with the contract's defaults for keys left out, or the
            auto costs.
          additionalProperties: { type: [number, "null"] }
