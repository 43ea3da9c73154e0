// The parts of three.js that md view's page uses, bundled by esbuild into three.min.js: one
// classic script that sets window.THREE, since module scripts do not load from file://.
// README.md beside this file says how to rebuild it.
export {
  Color,
  DirectionalLight,
  DoubleSide,
  HemisphereLight,
  Mesh,
  MeshBasicMaterial,
  MeshStandardMaterial,
  Object3D,
  PerspectiveCamera,
  Scene,
  WebGLRenderer,
} from 'three';
export { OrbitControls } from 'three/addons/controls/OrbitControls.js';
export { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
