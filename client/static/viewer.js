// The preview's 3D view: the latest refinement's GLB in three.js, turned with OrbitControls.
//
// startViewer(canvas) returns null when the browser has no WebGL (the page then
// keeps only the MJPEG image), else {show(buffer)}: show() replaces the mesh by
// the GLB in an ArrayBuffer, keeping the camera the user has chosen (the camera is
// fitted to the first mesh only).  parseGlb reads the GLB the client writes (one
// mesh, one triangle primitive, tightly packed POSITION and indices).
import * as THREE from "three";
import { OrbitControls } from "/static/OrbitControls.js";

const GLB_MAGIC = 0x46546c67; // "glTF"
const CHUNK_JSON = 0x4e4f534a;
const CHUNK_BIN = 0x004e4942;
const COMPONENTS = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4 };
const ARRAYS = { 5121: Uint8Array, 5123: Uint16Array, 5125: Uint32Array, 5126: Float32Array };
// Direction from the model's centre to the camera: azimuth 30, elevation 20 degrees
// (sgi.render's DEFAULT_VIEW, a three-quarter front view of a model facing -z).
const VIEW = new THREE.Vector3(
  Math.sin(Math.PI / 6) * Math.cos(Math.PI / 9),
  Math.sin(Math.PI / 9),
  -Math.cos(Math.PI / 6) * Math.cos(Math.PI / 9),
);

export function parseGlb(buffer) {
  const view = new DataView(buffer);
  if (buffer.byteLength < 20 || view.getUint32(0, true) !== GLB_MAGIC) {
    throw new Error("not a GLB file");
  }
  let offset = 12;
  let json = null;
  let bin = null;
  while (offset + 8 <= buffer.byteLength) {
    const length = view.getUint32(offset, true);
    const type = view.getUint32(offset + 4, true);
    const start = offset + 8;
    if (start + length > buffer.byteLength) throw new Error("GLB chunk past the end");
    if (type === CHUNK_JSON) {
      json = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, start, length)));
    } else if (type === CHUNK_BIN) {
      bin = { start, length };
    }
    offset = start + length;
  }
  if (json === null || bin === null) throw new Error("GLB without a JSON or a binary chunk");
  function accessor(index) {
    const a = json.accessors[index];
    const bufferView = json.bufferViews[a.bufferView];
    const Type = ARRAYS[a.componentType];
    const size = COMPONENTS[a.type];
    if (Type === undefined || size === undefined) throw new Error("unsupported GLB accessor");
    const bytes = Type.BYTES_PER_ELEMENT;
    if (bufferView.byteStride && bufferView.byteStride !== size * bytes) {
      throw new Error("interleaved GLB buffers are not supported");
    }
    const begin = bin.start + (bufferView.byteOffset || 0) + (a.byteOffset || 0);
    const end = begin + a.count * size * bytes;
    if (end > bin.start + bin.length) throw new Error("GLB accessor past its buffer");
    return { array: new Type(buffer.slice(begin, end)), size };
  }
  const primitive = json.meshes[0].primitives[0];
  if ((primitive.mode === undefined ? 4 : primitive.mode) !== 4) {
    throw new Error("the GLB's mesh is not triangles");
  }
  const geometry = new THREE.BufferGeometry();
  const position = accessor(primitive.attributes.POSITION);
  geometry.setAttribute("position", new THREE.BufferAttribute(position.array, 3));
  if (primitive.indices !== undefined) {
    geometry.setIndex(new THREE.BufferAttribute(accessor(primitive.indices).array, 1));
  }
  geometry.computeVertexNormals();
  geometry.computeBoundingSphere();
  return geometry;
}

export function startViewer(canvas) {
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
  } catch (error) {
    return null; // no WebGL context: the MJPEG image stays the preview
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0x333333);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 100);
  scene.add(camera);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 1.2));
  const key = new THREE.DirectionalLight(0xffffff, 1.6);
  key.position.set(1, 1, 1);
  camera.add(key); // the key light turns with the camera
  const material = new THREE.MeshStandardMaterial({
    color: 0xb8b8c8,
    roughness: 0.6,
    metalness: 0.0,
    side: THREE.DoubleSide,
  });
  const controls = new OrbitControls(camera, canvas);
  controls.enableDamping = false;
  let mesh = null;

  function draw() {
    const width = canvas.clientWidth;
    const height = canvas.clientHeight;
    if (canvas.width !== Math.round(width * renderer.getPixelRatio())) {
      renderer.setSize(width, height, false);
      camera.aspect = width / Math.max(height, 1);
      camera.updateProjectionMatrix();
    }
    renderer.render(scene, camera);
  }
  controls.addEventListener("change", draw);

  function fit(sphere) {
    const fov = THREE.MathUtils.degToRad(camera.fov);
    const distance = sphere.radius / Math.sin(fov / 2) / 0.9;
    camera.near = distance / 100;
    camera.far = distance * 100;
    camera.position.copy(sphere.center).addScaledVector(VIEW, distance);
    controls.target.copy(sphere.center);
    camera.updateProjectionMatrix();
    controls.update();
  }

  function show(buffer) {
    const geometry = parseGlb(buffer);
    const first = mesh === null;
    if (first) {
      mesh = new THREE.Mesh(geometry, material);
      scene.add(mesh);
    } else {
      mesh.geometry.dispose();
      mesh.geometry = geometry;
    }
    if (first) fit(geometry.boundingSphere);
    draw();
  }

  window.addEventListener("resize", draw);
  draw();
  return { show };
}
