openapi: 3.0.3
info:
  title: adit map server (aditd) REST API
  version: 0.1.0
  description: >
    Volumetric maps: create maps and runs, ingest posed measurements (acknowledged once durable
    in the write-ahead log), query meshes, trajectories, drift, view banks, snapshots and
    comparisons. docs/api.md is the prose reference; gRPC (proto/adit/v1) offers the same facade.
servers:
  - url: http://127.0.0.1:8080
security:
  - {}
  - bearer: []
tags:
  - name: maps
  - name: runs
  - name: queries
  - name: operations
paths:
  /v1/maps:
    post:
      tags: [maps]
      summary: Create a map (write scope)
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/CreateMapRequest'}
            example: {name: m1, voxel_size_m: 0.05, truncation_m: 0.15}
      responses:
        '201': {description: Created, content: {application/json: {schema: {$ref: '#/components/schemas/MapInfo'}}}}
        '400': {$ref: '#/components/responses/Error'}
        '401': {$ref: '#/components/responses/Error'}
        '403': {$ref: '#/components/responses/Error'}
        '409': {$ref: '#/components/responses/Error'}
    get:
      tags: [maps]
      summary: List maps (read scope)
      responses:
        '200':
          description: Maps sorted by name
          content:
            application/json:
              schema:
                type: object
                properties:
                  maps: {type: array, items: {$ref: '#/components/schemas/MapInfo'}}
        '401': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}:
    parameters: [{$ref: '#/components/parameters/map'}]
    get:
      tags: [maps]
      summary: One map (read scope)
      responses:
        '200': {description: The map, content: {application/json: {schema: {$ref: '#/components/schemas/MapInfo'}}}}
        '404': {$ref: '#/components/responses/Error'}
    delete:
      tags: [maps]
      summary: Delete a map, its runs, WAL and snapshots (write scope)
      responses:
        '200':
          description: Deleted
          content: {application/json: {schema: {type: object, properties: {deleted: {type: string}}}}}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/wait:
    parameters: [{$ref: '#/components/parameters/map'}]
    get:
      tags: [maps]
      summary: Wait until every batch up to seq is fused (read scope)
      parameters:
        - {name: seq, in: query, required: true, schema: {type: integer, format: int64, minimum: 0}}
        - {name: timeout_ms, in: query, schema: {type: integer, default: 10000}}
      responses:
        '200': {description: Fused}
        '400': {$ref: '#/components/responses/Error'}
        '404': {$ref: '#/components/responses/Error'}
        '503': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/runs:
    parameters: [{$ref: '#/components/parameters/map'}]
    post:
      tags: [runs]
      summary: Create a run (write scope)
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/CreateRunRequest'}
            example: {name: r1}
      responses:
        '201': {description: Created, content: {application/json: {schema: {$ref: '#/components/schemas/RunInfo'}}}}
        '400': {$ref: '#/components/responses/Error'}
        '404': {$ref: '#/components/responses/Error'}
        '409': {$ref: '#/components/responses/Error'}
        '412': {$ref: '#/components/responses/Error'}
    get:
      tags: [runs]
      summary: List the map's runs (read scope)
      responses:
        '200':
          description: Runs sorted by name
          content:
            application/json:
              schema:
                type: object
                properties:
                  runs: {type: array, items: {$ref: '#/components/schemas/RunInfo'}}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/runs/{run}:
    parameters: [{$ref: '#/components/parameters/map'}, {$ref: '#/components/parameters/run'}]
    get:
      tags: [runs]
      summary: One run with its acknowledged and fused counters (read scope)
      responses:
        '200': {description: The run, content: {application/json: {schema: {$ref: '#/components/schemas/RunInfo'}}}}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/runs/{run}/stop:
    parameters: [{$ref: '#/components/parameters/map'}, {$ref: '#/components/parameters/run'}]
    post:
      tags: [runs]
      summary: Stop the run's server-side source (write scope; a no-op for pushed runs)
      responses:
        '200': {description: The run, content: {application/json: {schema: {$ref: '#/components/schemas/RunInfo'}}}}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/runs/{run}/measurements:
    parameters: [{$ref: '#/components/parameters/map'}, {$ref: '#/components/parameters/run'}]
    post:
      tags: [runs]
      summary: Ingest a batch of measurements (write scope); answered once durable
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: '#/components/schemas/IngestRequest'}
          application/x-protobuf:
            schema:
              type: string
              format: binary
              description: A serialised adit.v1.IngestRequest (proto/adit/v1/measurements.proto)
      responses:
        '200':
          description: Acknowledged (in the WAL and fsync'ed)
          content:
            application/json:
              schema:
                type: object
                properties:
                  acked_seq: {type: integer, format: int64, description: the map's sequence number of this batch}
                  measurements: {type: integer}
        '400': {$ref: '#/components/responses/Error'}
        '404': {$ref: '#/components/responses/Error'}
        '409': {$ref: '#/components/responses/Error'}
        '413': {$ref: '#/components/responses/Error'}
        '429': {$ref: '#/components/responses/Error'}
        '503': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/runs/{run}/trajectory:
    parameters: [{$ref: '#/components/parameters/map'}, {$ref: '#/components/parameters/run'}]
    get:
      tags: [runs]
      summary: The run's poses in acknowledgement order (read scope)
      responses:
        '200': {description: Trajectory, content: {application/json: {schema: {$ref: '#/components/schemas/Trajectory'}}}}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/runs/{run}/drift:
    parameters: [{$ref: '#/components/parameters/map'}, {$ref: '#/components/parameters/run'}]
    get:
      tags: [runs]
      summary: Drift statistics of the run (read scope)
      responses:
        '200': {description: Drift, content: {application/json: {schema: {$ref: '#/components/schemas/Drift'}}}}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/mesh:
    parameters: [{$ref: '#/components/parameters/map'}]
    get:
      tags: [queries]
      summary: The published mesh, whole or as a delta of blocks (read scope)
      parameters:
        - {name: format, in: query, description: 'qmesh: deltas only (with since), the quantised block encoding of docs/api.md', schema: {type: string, enum: [ply, obj, glb, qmesh], default: ply}}
        - name: bbox
          in: query
          description: minx,miny,minz,maxx,maxy,maxz in the world frame (metres)
          schema: {type: string, example: '0,0,0,2,2,1'}
        - name: since
          in: query
          description: Only blocks changed after this mesh version (JSON delta); 0 = every block
          schema: {type: integer, format: int64}
        - name: wait_seq
          in: query
          description: First wait (up to 30 s) until this batch seq is fused
          schema: {type: integer, format: int64}
      responses:
        '200':
          description: The welded mesh (without since) or a JSON delta (with since)
          headers:
            X-Adit-Mesh-Version: {schema: {type: string}, description: version of the mesh the answer was cut from}
            X-Adit-Vertex-Count: {schema: {type: integer}}
            X-Adit-Triangle-Count: {schema: {type: integer}}
          content:
            application/ply: {schema: {type: string, format: binary}}
            text/plain: {schema: {type: string}}
            model/gltf-binary: {schema: {type: string, format: binary}}
            application/json: {schema: {$ref: '#/components/schemas/MeshDelta'}}
        '400': {$ref: '#/components/responses/Error'}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/views:
    parameters: [{$ref: '#/components/parameters/map'}]
    get:
      tags: [queries]
      summary: The views recorded in the voxel containing a world point (read scope)
      parameters:
        - {name: x, in: query, required: true, schema: {type: number}}
        - {name: y, in: query, required: true, schema: {type: number}}
        - {name: z, in: query, required: true, schema: {type: number}}
      responses:
        '200':
          description: Views
          content:
            application/json:
              schema:
                type: object
                properties:
                  voxel: {type: array, items: {type: integer}, minItems: 3, maxItems: 3}
                  views: {type: array, items: {$ref: '#/components/schemas/View'}}
        '400': {$ref: '#/components/responses/Error'}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/snapshot:
    parameters: [{$ref: '#/components/parameters/map'}]
    post:
      tags: [queries]
      summary: Take a snapshot now (write scope)
      responses:
        '201': {description: Snapshot, content: {application/json: {schema: {$ref: '#/components/schemas/Snapshot'}}}}
        '404': {$ref: '#/components/responses/Error'}
    get:
      tags: [queries]
      summary: The newest snapshot on disk (read scope)
      responses:
        '200': {description: Snapshot, content: {application/json: {schema: {$ref: '#/components/schemas/Snapshot'}}}}
        '404': {$ref: '#/components/responses/Error'}
  /v1/maps/{map}/compare:
    parameters: [{$ref: '#/components/parameters/map'}]
    get:
      tags: [queries]
      summary: Compare the map's mesh with a reference PLY on the server (read scope)
      parameters:
        - {name: reference, in: query, required: true, schema: {type: string}, description: path of a PLY file}
        - {name: run, in: query, schema: {type: string}, description: must be empty for now}
        - {name: sampling, in: query, schema: {type: string, enum: [area, vertices], default: area}}
        - {name: samples_per_m2, in: query, schema: {type: number, default: 2500}}
        - {name: seed, in: query, schema: {type: integer, default: 1}}
        - {name: max_distance_m, in: query, schema: {type: number}}
        - {name: thresholds, in: query, schema: {type: string, example: '0.01,0.05'}}
      responses:
        '200': {description: Distances, content: {application/json: {schema: {$ref: '#/components/schemas/Compare'}}}}
        '400': {$ref: '#/components/responses/Error'}
        '404': {$ref: '#/components/responses/Error'}
        '412': {$ref: '#/components/responses/Error'}
  /healthz:
    get:
      tags: [operations]
      summary: Liveness (no authentication)
      security: [{}]
      responses:
        '200': {description: OK, content: {application/json: {schema: {type: object, properties: {status: {type: string}}}}}}
  /metrics:
    get:
      tags: [operations]
      summary: Prometheus metrics (read scope)
      responses:
        '200': {description: Text exposition format 0.0.4, content: {text/plain: {schema: {type: string}}}}
        '401': {$ref: '#/components/responses/Error'}
components:
  securitySchemes:
    bearer: {type: http, scheme: bearer, description: 'tokens with "read" or "write" scope (config file key "tokens")'}
  parameters:
    map: {name: map, in: path, required: true, schema: {type: string, pattern: '^[A-Za-z0-9_.-]{1,64}$'}}
    run: {name: run, in: path, required: true, schema: {type: string, pattern: '^[A-Za-z0-9_.-]{1,64}$'}}
  responses:
    Error:
      description: An error
      content:
        application/json:
          schema: {$ref: '#/components/schemas/Error'}
  schemas:
    Error:
      type: object
      required: [error]
      properties:
        error:
          type: object
          required: [code, message]
          properties:
            code: {type: string, example: INVALID_ARGUMENT, description: gRPC canonical code name}
            message: {type: string}
            field: {type: string, nullable: true, example: 'measurements[0].T_W_S'}
    Matrix4:
      type: array
      description: row-major 4x4 rigid transform
      items: {type: number}
      minItems: 16
      maxItems: 16
    Matrix6:
      type: array
      description: row-major 6x6 covariance (x, y, z, rx, ry, rz)
      items: {type: number}
      minItems: 36
      maxItems: 36
    Weights:
      type: object
      properties:
        kind: {type: string, enum: [constant, stereo], default: constant}
        constant_weight: {type: number, default: 1}
        sigma_disparity_px: {type: number, default: 0.3}
        focal_px: {type: number, default: 500}
        baseline_m: {type: number, default: 0.12}
        sigma_ref_m: {type: number, default: 0.01}
        drop_off: {type: boolean, default: true}
        drop_off_start_m: {type: number, default: -1}
    MapConfig:
      type: object
      properties:
        voxel_size_m: {type: number, default: 0.05}
        truncation_m: {type: number, default: 0.15}
        max_weight: {type: number, default: 1000}
        track_moments: {type: boolean, default: true}
        space_carving: {type: boolean, default: false}
        lateral_kernel_voxels: {type: number, default: 0.5}
        mesh_min_weight: {type: number, default: 0}
        mesh_max_sigma_m: {type: number, default: 0, description: 'mesh where the fused 1-sigma is at most this (needs stereo weights); 0 = off'}
        per_run_meshes: {type: boolean, default: false, description: 'also fuse every run into its own volume (compare by run)'}
        weights: {$ref: '#/components/schemas/Weights'}
    CreateMapRequest:
      allOf:
        - type: object
          required: [name]
          properties:
            name: {type: string}
        - {$ref: '#/components/schemas/MapConfig'}
    MapInfo:
      allOf:
        - {$ref: '#/components/schemas/MapConfig'}
        - type: object
          properties:
            name: {type: string}
            created_ns: {type: integer, format: int64}
            runs: {type: array, items: {type: string}}
            acked_seq: {type: integer, format: int64}
            fused_seq: {type: integer, format: int64}
            meshed_seq: {type: integer, format: int64, description: last batch in the published mesh (meshing is coalesced)}
            acked_measurements: {type: integer, format: int64}
            fused_measurements: {type: integer, format: int64}
            queue_depth: {type: integer}
            mesh_version: {type: integer, format: int64}
            mesh_blocks: {type: integer}
            voxel_count: {type: integer}
            block_count: {type: integer}
            memory_bytes: {type: integer}
            wal_bytes: {type: integer}
            snapshot_count: {type: integer}
            last_snapshot_seq: {type: integer, format: int64, nullable: true}
            fusion_errors: {type: integer, format: int64}
            last_fusion_error: {type: string}
    CreateRunRequest:
      type: object
      required: [name]
      properties:
        name: {type: string}
        source:
          oneOf:
            - {type: string, enum: [pushed, replay, simulator, aravis], default: pushed}
            - {$ref: '#/components/schemas/SourceConfig'}
        source_uri: {type: string}
    SourceConfig:
      type: object
      description: A server-side source (docs/api.md "Server-side sources"); errors name source.<key>
      required: [kind]
      additionalProperties: false
      properties:
        kind: {type: string, enum: [simulator, replay, aravis]}
        scene: {type: string, default: edgar}
        motion: {type: string, enum: [out-and-back, out], default: out-and-back}
        speed_m_per_s: {type: number, default: 0.4, exclusiveMinimum: 0, maximum: 5}
        frame_rate_hz: {type: number, default: 7, exclusiveMinimum: 0, maximum: 100}
        width_px: {type: integer, default: 640, minimum: 64, maximum: 4096}
        height_px: {type: integer, default: 512, minimum: 64, maximum: 4096}
        seed: {type: integer, default: 1}
        data_dir: {type: string}
        dataset: {type: string}
        sensors: {type: array, items: {type: string}}
        max_frames: {type: integer, default: -1}
        real_time: {type: boolean, default: false}
        max_disparity_px: {type: integer, default: 0}
        max_depth_m: {type: number, default: 10}
        cameras:
          type: array
          description: aravis, one per rig of the calibration
          items:
            type: object
            required: [left, right]
            additionalProperties: false
            properties:
              left: {type: string, description: IPv4 address or Aravis device id}
              right: {type: string}
              left_name: {type: string}
              right_name: {type: string}
        calibration: {type: string, description: aravis; a dataset directory or a calibration file}
        trigger: {type: string, enum: [free-run, software, hardware], default: free-run}
        pairing_tolerance_ms: {type: number, default: 0, minimum: 0}
    SourceProgress:
      type: object
      properties:
        state: {type: string, enum: [starting, running, finished, stopped, failed, interrupted]}
        frames_total: {type: integer}
        frames_processed: {type: integer}
        frames_tracked: {type: integer}
        frames_lost: {type: integer}
        seconds: {type: number}
        frames_per_s: {type: number}
        error: {type: string}
        resumes: {type: integer, description: times resumed after a restart of aditd}
    RunInfo:
      type: object
      properties:
        map: {type: string}
        name: {type: string}
        source: {type: string}
        source_uri: {type: string}
        created_ns: {type: integer, format: int64}
        acked_batches: {type: integer, format: int64}
        acked_measurements: {type: integer, format: int64}
        acked_seq: {type: integer, format: int64}
        fused_batches: {type: integer, format: int64}
        fused_measurements: {type: integer, format: int64}
        fused_seq: {type: integer, format: int64}
        source_config: {$ref: '#/components/schemas/SourceConfig'}
        progress: {$ref: '#/components/schemas/SourceProgress'}
    Measurement:
      type: object
      required: [T_W_S]
      properties:
        kind: {type: string, enum: [points, depth], default: points}
        view_id: {type: integer, minimum: 0, maximum: 4294967295}
        stamp_ns: {type: integer, format: int64, minimum: 0}
        T_W_S: {$ref: '#/components/schemas/Matrix4'}
        covariance: {$ref: '#/components/schemas/Matrix6'}
        origin_S: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        points_S:
          type: array
          items: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        sigma_m:
          oneOf:
            - {type: number}
            - {type: array, items: {type: number}}
        width: {type: integer}
        height: {type: integer}
        fx: {type: number}
        fy: {type: number}
        cx: {type: number}
        cy: {type: number}
        depth: {type: string, format: byte, description: base64 of width*height little-endian float32 (metres) or uint16 (raw) values}
        depth_encoding: {type: string, enum: [f32, u16]}
        depth_scale: {type: number, description: raw units per metre for uint16 depth}
        min_depth_m: {type: number, default: 0.1}
        max_depth_m: {type: number, default: 10}
    IngestRequest:
      type: object
      required: [measurements]
      properties:
        measurements: {type: array, items: {$ref: '#/components/schemas/Measurement'}}
    Pose:
      type: object
      properties:
        seq: {type: integer, format: int64}
        index: {type: integer}
        stamp_ns: {type: integer, format: int64}
        view_id: {type: integer}
        T_W_S: {$ref: '#/components/schemas/Matrix4'}
        covariance: {allOf: [{$ref: '#/components/schemas/Matrix6'}], nullable: true}
        tracking:
          type: object
          description: batches with a tracked body pose (server-side sources)
          properties:
            reference: {type: integer}
            reference_switched: {type: boolean}
            inlier_ratio: {type: number}
            position_error_m: {type: number, nullable: true}
    Trajectory:
      type: object
      properties:
        map: {type: string}
        run: {type: string}
        poses: {type: array, items: {$ref: '#/components/schemas/Pose'}}
    Drift:
      type: object
      properties:
        map: {type: string}
        run: {type: string}
        measurements: {type: integer}
        distance_travelled_m: {type: number}
        duration_ns: {type: integer, format: int64}
        sigma_position_m: {type: number, nullable: true}
        sigma_heading_rad: {type: number, nullable: true}
        max_sigma_position_m: {type: number, nullable: true}
        sigma_position_percent: {type: number, nullable: true}
        reference_switches: {type: integer, nullable: true}
        mean_inlier_ratio: {type: number, nullable: true}
        last_inlier_ratio: {type: number, nullable: true}
        measured_error_m: {type: number, nullable: true}
        measured_error_percent: {type: number, nullable: true}
        points:
          type: array
          items:
            type: object
            properties:
              stamp_ns: {type: integer, format: int64}
              distance_m: {type: number}
              sigma_position_m: {type: number}
              error_m: {type: number, nullable: true}
        progress: {$ref: '#/components/schemas/SourceProgress'}
    View:
      type: object
      properties:
        view_id: {type: integer}
        run: {type: string}
        stamp_ns: {type: integer, format: int64}
        T_W_S: {$ref: '#/components/schemas/Matrix4'}
        covariance: {$ref: '#/components/schemas/Matrix6'}
    Snapshot:
      type: object
      properties:
        map: {type: string}
        seq: {type: integer, format: int64}
        created_ns: {type: integer, format: int64}
        directory: {type: string}
        bytes: {type: integer, format: int64}
        seconds: {type: number}
    MeshBlock:
      type: object
      properties:
        block: {type: array, items: {type: integer}, minItems: 3, maxItems: 3, description: leaf origin in voxel indices}
        version: {type: integer, format: int64}
        vertex_count: {type: integer}
        triangle_count: {type: integer}
        data: {type: string, format: byte, description: this block's mesh in the requested format, base64}
    MeshDelta:
      type: object
      properties:
        version: {type: integer, format: int64}
        format: {type: string}
        mime_type: {type: string}
        delta: {type: boolean}
        reset: {type: boolean}
        vertex_count: {type: integer}
        triangle_count: {type: integer}
        changed: {type: array, items: {$ref: '#/components/schemas/MeshBlock'}}
        removed:
          type: array
          items: {type: array, items: {type: integer}, minItems: 3, maxItems: 3}
    DistanceStatistics:
      type: object
      properties:
        matched_count: {type: integer}
        unmatched_count: {type: integer}
        invalid_count: {type: integer}
        mean_signed_m: {type: number}
        mean_abs_m: {type: number}
        rms_m: {type: number}
        std_m: {type: number}
        min_signed_m: {type: number}
        max_signed_m: {type: number}
        max_abs_m: {type: number}
        p50_abs_m: {type: number}
        p90_abs_m: {type: number}
        p95_abs_m: {type: number}
        p99_abs_m: {type: number}
        within:
          type: array
          items:
            type: object
            properties:
              threshold_m: {type: number}
              count: {type: integer}
              share: {type: number}
    Compare:
      type: object
      properties:
        mesh_version: {type: integer, format: int64}
        map_triangles: {type: integer}
        reference_triangles: {type: integer}
        map_to_reference: {$ref: '#/components/schemas/DistanceStatistics'}
        reference_to_map: {$ref: '#/components/schemas/DistanceStatistics'}
        mean_abs_m: {type: number}
        hausdorff_m: {type: number}
        complete: {type: boolean}
