// mocapd's JavaScript client (docs/protocol.md): subscribe over ZeroMQ in Node
// (`connect({zmq})`) or through the viewer's WebSocket bridge (`connect({ws})`), one
// decoder for both.
export { MocapClient, MocapEvent, connect, prefixesFor } from "./client.js";
export {
  KINDS, MAX_COUNT, MAX_FRAME_SIZE, ProtocolError, SCHEMA_MAJOR, SCHEMA_MINOR,
  decodeFrame, decodePosture, decodeSensors, decodeSkeleton, decodeStatus, f32,
  isValidName, parseTopic, splitFrame, subscription, unpack,
} from "./decode.js";
export { boneTransforms, forwardKinematics, gmMatrix, quaternionMatrix } from "./kinematics.js";
