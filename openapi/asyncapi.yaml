asyncapi: 3.0.0
info:
  title: wncs-edge zenoh front
  version: 0.1.0
  description: |
    The zenoh keys and payloads of the edge controller (SPEC §5), seen from the service:
    it receives the devices' messages and sends the schedule and the commands.

    A slot's messages come in one of two forms, beside each other on the same plant:

    - **per device**: the access point puts the CSI on `wncs/{plant}/csi`, every sensor
      its packet on `wncs/{plant}/sensor/{m}` and every actuator its ACK on
      `wncs/{plant}/ack/{n}` (all of slot t−1's packets before the CSI of slot t, which
      closes slot t−1 and opens slot t); the service answers on `wncs/{plant}/schedule`
      and `wncs/{plant}/actuator/{n}/cmd`;
    - **aggregated frames**: a radio gateway puts one frame a slot on
      `wncs/{plant}/uplink`, the `/step` body of the HTTP API (the CSI of slot t and the
      packets of slot t−1); the service answers with one frame on
      `wncs/{plant}/downlink`, the `/step` reply. Each frame is JSON or a compact binary
      layout, named by the zenoh encoding of the message (its `contentType` here); the
      downlink takes the form of the uplink that it answers.

    A slot stepped by per-device messages is answered on the per-device keys only, one
    stepped by an uplink on the downlink only. The queryable `wncs/{plant}/step` takes
    the `/step` body (JSON or the binary uplink) and answers the reply in the same form.

    Slot semantics are those of `POST /step` (openapi.json): the next slot steps; a
    message for a closed slot is late, a repeat of the open slot a duplicate; both, and
    messages that do not parse or that the plant refuses (the HTTP API's 422), are
    dropped and counted in `wncs_zenoh_dropped_total{plant, reason}` (reasons `late`,
    `duplicate`, `malformed`, `unscheduled`, `unknown_plant`, `overflow`); none is
    fatal. Floats in JSON are written so that they read back exactly (Python's `repr`);
    in the binary layouts they are IEEE 754 float64.

    Scale-out (docs/service.md, Scale-out): instances that share the plants announce
    them on the `wncs/@…` keys (verbatim chunks, which no wildcard of the plants' keys
    matches), replicate each plant's snapshot to a standby, and stamp every reply,
    downlink frame and actuator command with the plant's `epoch`, raised by every
    takeover; actuators apply only the commands of the highest epoch they have seen. A
    service that is not sharded sends no epoch (epoch 0) and uses none of these keys.
defaultContentType: application/json

servers:
  edge:
    host: 127.0.0.1:7447
    protocol: zenoh
    description: |
      The service's zenoh session (`--zenoh-listen`, `WNCS_ZENOH__LISTEN`; peer or
      client mode), on `tcp/` or `tls/` endpoints. Who may connect, and what each peer
      may put, query or subscribe to, is zenoh's to enforce: user/password
      authentication, TLS with client certificates, and the access control of
      `deploy/zenoh-acl.json5` (docs/service.md, Security).
    security:
      - $ref: '#/components/securitySchemes/userPassword'
      - $ref: '#/components/securitySchemes/clientCertificate'

channels:
  csi:
    address: wncs/{plant}/csi
    title: CSI of a slot (per device)
    description: The access point's CSI of slot t; it closes slot t−1 with the packets that came for it and opens slot t.
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
    messages:
      csi:
        $ref: '#/components/messages/csi'
  sensor:
    address: wncs/{plant}/sensor/{m}
    title: A sensor's packet (per device)
    description: Sensor m's measurement, sent in slot `slot` on the channel it was scheduled on.
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
      m:
        description: The sensor, 0 … M−1.
    messages:
      sensor:
        $ref: '#/components/messages/sensor'
  ack:
    address: wncs/{plant}/ack/{n}
    title: An actuator's ACK (per device)
    description: Actuator n received its command of slot `slot`.
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
      n:
        description: The actuator, 0 … N−1.
    messages:
      ack:
        $ref: '#/components/messages/ack'
  uplink:
    address: wncs/{plant}/uplink
    title: Uplink frame (aggregated)
    description: One message a slot, the `/step` body (what a radio gateway forwards).
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
    messages:
      uplinkJson:
        $ref: '#/components/messages/uplinkJson'
      uplinkBinary:
        $ref: '#/components/messages/uplinkBinary'
  schedule:
    address: wncs/{plant}/schedule
    title: The slot's reply (per device)
    description: The `/step` reply of the slot that a per-device CSI opened.
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
    messages:
      schedule:
        $ref: '#/components/messages/stepReply'
  actuatorCommand:
    address: wncs/{plant}/actuator/{n}/cmd
    title: An actuator's command (per device)
    description: The command of actuator n in slot `slot`, to each actuator with a channel in that slot.
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
      n:
        description: The actuator, 0 … N−1.
    messages:
      command:
        $ref: '#/components/messages/command'
  downlink:
    address: wncs/{plant}/downlink
    title: Downlink frame (aggregated)
    description: The reply to an uplink frame, in the uplink's form.
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
    messages:
      downlinkJson:
        $ref: '#/components/messages/stepReply'
      downlinkBinary:
        $ref: '#/components/messages/downlinkBinary'
  step:
    address: wncs/{plant}/step
    title: Step queryable
    description: |
      A zenoh query with the `/step` body as its payload (JSON, or the binary uplink
      layout named by the query's encoding); the service answers one reply: the `/step`
      reply in the same form, or an error reply (JSON) for 404 (no such plant), 409 (the
      slot was answered with another body, or is older) and 422 (bad input, the fields
      named). A query does not publish on the other keys.
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
    messages:
      request:
        $ref: '#/components/messages/uplinkJson'
      requestBinary:
        $ref: '#/components/messages/uplinkBinary'
      reply:
        $ref: '#/components/messages/stepReply'
      replyBinary:
        $ref: '#/components/messages/downlinkBinary'
      error:
        $ref: '#/components/messages/stepError'

  ownerToken:
    address: wncs/@owner/{plant}/{instance}/{epoch}
    title: A plant's owner (scale-out, liveliness token)
    description: |
      A zenoh liveliness token (no payload) that instance `instance` declares for each
      plant it serves, at the plant's epoch; it goes when the plant is deleted or served
      elsewhere, when the instance stops, and by zenoh when its session ends (a killed
      or partitioned instance). Every instance follows the tokens (a liveliness
      subscriber with history): the owner of a plant is the holder of the highest epoch.
      A plant deleted on its owner: the owner declares the token with the epoch chunk
      `retired` (for 10 s) before its plant token goes, and a standby drops the plant's
      snapshot instead of taking it over.
    parameters:
      plant:
        $ref: '#/components/parameters/plant'
      instance:
        $ref: '#/components/parameters/instance'
      epoch:
        description: The plant's epoch on that instance, an integer ≥ 0, or `retired`.
    messages:
      token:
        $ref: '#/components/messages/livelinessToken'
  instance:
    address: wncs/@instance/{instance}
    title: An instance (scale-out, liveliness token and queryable)
    description: |
      Each instance declares this liveliness token for itself and answers queries on the
      key with `{"instance", "url", "rule"}`: its name, its HTTP address and the
      fingerprint of its sharding rule.
    parameters:
      instance:
        $ref: '#/components/parameters/instance'
    messages:
      token:
        $ref: '#/components/messages/livelinessToken'
      info:
        $ref: '#/components/messages/instanceInfo'
  stateReplica:
    address: wncs/@state/{instance}/{plant}
    title: A plant's replicated snapshot (scale-out)
    description: |
      The owner `instance` puts the plant's snapshot here every `state.every` stepped
      slots and after create and reset (what it writes to its state directory, with
      `epoch` and `owner`); the instances that stand by for it (`--standby-for`) keep
      the latest one. A zenoh delete on the key: the plant was deleted.
    parameters:
      instance:
        $ref: '#/components/parameters/instance'
      plant:
        $ref: '#/components/parameters/plant'
    messages:
      snapshot:
        $ref: '#/components/messages/plantSnapshot'

operations:
  receiveCsi:
    action: receive
    channel:
      $ref: '#/channels/csi'
    summary: Close slot t−1 and open slot t.
  receiveSensor:
    action: receive
    channel:
      $ref: '#/channels/sensor'
    summary: A packet of the open slot, buffered until the next CSI.
  receiveAck:
    action: receive
    channel:
      $ref: '#/channels/ack'
    summary: An ACK of the open slot, buffered until the next CSI.
  receiveUplink:
    action: receive
    channel:
      $ref: '#/channels/uplink'
    summary: Step the slot of the frame.
  sendSchedule:
    action: send
    channel:
      $ref: '#/channels/schedule'
  sendActuatorCommand:
    action: send
    channel:
      $ref: '#/channels/actuatorCommand'
  sendDownlink:
    action: send
    channel:
      $ref: '#/channels/downlink'
  step:
    action: receive
    channel:
      $ref: '#/channels/step'
    summary: Step a slot and answer its reply.
    messages:
      - $ref: '#/channels/step/messages/request'
      - $ref: '#/channels/step/messages/requestBinary'
    reply:
      channel:
        $ref: '#/channels/step'
      messages:
        - $ref: '#/channels/step/messages/reply'
        - $ref: '#/channels/step/messages/replyBinary'
        - $ref: '#/channels/step/messages/error'

  announcePlant:
    action: send
    channel:
      $ref: '#/channels/ownerToken'
    summary: Declare the token of a plant this instance serves.
  followPlants:
    action: receive
    channel:
      $ref: '#/channels/ownerToken'
    summary: Follow the other instances' tokens (redirects, takeovers, stepping down).
  announceInstance:
    action: send
    channel:
      $ref: '#/channels/instance'
    summary: Declare this instance and answer queries for its address.
  askInstances:
    action: receive
    channel:
      $ref: '#/channels/instance'
    summary: Ask the other instances their addresses and rules.
  replicateState:
    action: send
    channel:
      $ref: '#/channels/stateReplica'
    summary: Put a plant's snapshot for its standby.
  standBy:
    action: receive
    channel:
      $ref: '#/channels/stateReplica'
    summary: Keep the latest snapshot of each plant of the instances this one stands by for.

components:
  parameters:
    plant:
      description: The plant's id (`PUT /v1/plants/{plant_id}`; `default` for `POST /step`).
    instance:
      description: An instance's name (`cluster.instance`, `--instance`).

  securitySchemes:
    userPassword:
      type: userPassword
      description: zenoh user/password authentication (`WNCS_ZENOH__USERS` on the service, `--zenoh-credentials` on a client).
    clientCertificate:
      type: X509
      description: zenoh TLS with client certificates (`WNCS_ZENOH__MTLS`); the access control's subjects are user names or certificate common names.

  messages:
    livelinessToken:
      name: livelinessToken
      title: A zenoh liveliness token (no payload)
    instanceInfo:
      name: instanceInfo
      contentType: application/json
      payload:
        $ref: '#/components/schemas/InstanceInfo'
    plantSnapshot:
      name: plantSnapshot
      contentType: application/json
      payload:
        $ref: '#/components/schemas/PlantSnapshot'
    csi:
      name: csi
      contentType: application/json
      payload:
        $ref: '#/components/schemas/CsiMessage'
    sensor:
      name: sensor
      contentType: application/json
      payload:
        $ref: '#/components/schemas/SensorMessage'
    ack:
      name: ack
      contentType: application/json
      payload:
        $ref: '#/components/schemas/AckMessage'
    command:
      name: command
      contentType: application/json
      payload:
        $ref: '#/components/schemas/ActuatorCommand'
    uplinkJson:
      name: uplinkJson
      title: The /step body, JSON
      contentType: application/json
      payload:
        $ref: 'openapi.json#/components/schemas/StepRequest'
    stepReply:
      name: stepReply
      title: The /step reply, JSON
      contentType: application/json
      payload:
        $ref: 'openapi.json#/components/schemas/StepReply'
    stepError:
      name: stepError
      title: An error reply of the step queryable
      contentType: application/json
      payload:
        $ref: '#/components/schemas/StepError'
    uplinkBinary:
      name: uplinkBinary
      title: The /step body, binary (wncs/uplink/v1)
      contentType: application/octet-stream;wncs/uplink/v1
      summary: 16 + 8·D·L + 10·n_meas + 2·n_acks bytes, little-endian, fields back to back.
      description: |
        The fields of the JSON body in the order of `x-layout`, little-endian, without
        padding: the header (slot, D = M+N, L, the counts), the CSI row-major (sensors
        first), the measurements' values and then their sensors (in the same order), the
        ACKs. The frame's length must be the one its header gives; the floats must be
        finite. The checks that need the plant (shapes, scheduled devices, duplicates,
        gains > 0) are those of the JSON body.
      payload:
        type: string
        format: binary
      x-layout:
        byte-order: little-endian
        fields:
          - {name: slot, type: u64, description: 'the slot, 0 … 2^63 − 1'}
          - {name: D, type: u16, description: CSI rows, M+N}
          - {name: L, type: u16, description: CSI columns (channels)}
          - {name: n_meas, type: u16, description: measurements}
          - {name: n_acks, type: u16, description: ACKs}
          - {name: csi, type: f64, count: D*L, description: 'csi[d][l] at d*L + l'}
          - {name: values, type: f64, count: n_meas, description: "measurements[i].value"}
          - {name: sensors, type: u16, count: n_meas, description: "measurements[i].sensor"}
          - {name: acks, type: u16, count: n_acks, description: "acks[i]"}
    downlinkBinary:
      name: downlinkBinary
      title: The /step reply, binary (wncs/downlink/v1)
      contentType: application/octet-stream;wncs/downlink/v1
      summary: 56 + 8·C + 2·(M+N) + P bytes, little-endian, fields back to back.
      description: |
        The fields of the JSON reply in the order of `x-layout`, little-endian, without
        padding. `flags`: bit 0 `fallback`, bit 1 `diverged`, bit 2 `deadline_met`.
        `channels` holds `sensor_channels` then `actuator_channels`, −1 for null. The
        commands are one per actuator with a channel, in actuator order: `u[i]` is the
        command of the i-th actuator whose channel is not −1 (C of them). `policy` is
        UTF-8. A sharded service sends the plant's epoch in the message's zenoh
        attachment, in decimal ASCII (the layout has no field for it); no attachment is
        epoch 0.
      payload:
        type: string
        format: binary
      x-layout:
        byte-order: little-endian
        fields:
          - {name: slot, type: u64}
          - {name: missed_slots, type: u64}
          - {name: state_cost, type: f64, description: estimate.state_cost}
          - {name: estimation_cost, type: f64, description: estimate.estimation_cost}
          - {name: t_estimator, type: u32, description: timing_us.estimator}
          - {name: t_policy, type: u32, description: timing_us.policy}
          - {name: t_matching, type: u32, description: timing_us.matching}
          - {name: t_total, type: u32, description: timing_us.total}
          - {name: M, type: u16, description: sensors}
          - {name: N, type: u16, description: actuators}
          - {name: C, type: u16, description: commands}
          - {name: flags, type: u8}
          - {name: P, type: u8, description: bytes of the policy's name}
          - {name: u, type: f64, count: C, description: "commands[i].u"}
          - {name: channels, type: i16, count: M+N}
          - {name: policy, type: u8, count: P}

  schemas:
    CsiMessage:
      type: object
      additionalProperties: false
      required: [slot, csi]
      properties:
        slot:
          type: integer
          minimum: 0
          maximum: 9223372036854775807
          description: The slot this CSI opens.
        csi:
          type: array
          description: (M+N) rows × L linear gains, finite and > 0; sensors first.
          items:
            type: array
            items:
              type: number
              exclusiveMinimum: 0
    SensorMessage:
      type: object
      additionalProperties: false
      required: [slot, value]
      properties:
        slot:
          type: integer
          minimum: 0
          maximum: 9223372036854775807
          description: The slot the packet was sent in (the open slot).
        value:
          type: number
          description: y_m, finite.
    AckMessage:
      type: object
      additionalProperties: false
      required: [slot]
      properties:
        slot:
          type: integer
          minimum: 0
          maximum: 9223372036854775807
          description: The slot of the command that arrived (the open slot).
    ActuatorCommand:
      type: object
      additionalProperties: false
      required: [slot, u]
      properties:
        slot:
          type: integer
          minimum: 0
          description: The slot the command is for.
        u:
          type: number
          description: The input to apply.
        epoch:
          type: integer
          minimum: 0
          description: The plant's epoch (a sharded service only; none is epoch 0). An
            actuator applies only the commands of the highest epoch it has seen.
    InstanceInfo:
      type: object
      required: [instance, url, rule]
      properties:
        instance:
          type: string
        url:
          type: string
          description: The instance's HTTP address.
        rule:
          type: string
          description: The first 16 hex digits of SHA-256 over the sorted instance names and assignments.
    PlantSnapshot:
      type: object
      required: [version, plant, config, scenario_hash, state, epoch, owner]
      description: The state file of the plant (docs/service.md, State across restarts).
      properties:
        version:
          type: integer
        plant:
          type: string
        config:
          $ref: 'openapi.json#/components/schemas/PlantConfig'
        scenario_hash:
          type: string
        state:
          type: object
          description: Slot, t, x̂, P and its factor, u_prev, AoI, the last schedule, request and reply, the policy stream and the scheduler memory.
        epoch:
          type: integer
          minimum: 0
        owner:
          type: string
    StepError:
      type: object
      additionalProperties: false
      required: [status, detail]
      properties:
        status:
          type: integer
          enum: [404, 409, 422]
        detail:
          oneOf:
            - type: string
            - type: array
              items:
                $ref: 'openapi.json#/components/schemas/ErrorItem'
