/* md view's gallery page: a grid of turntable thumbnails and one three.js viewer.
 *
 * A classic script (module scripts do not load from file://). The page's data is the JSON in
 * #md-gallery (md_cli.gallery.page writes it). Each mesh is a GLB, base64-encoded in
 * meshes/NNNN-P.js, which calls mdGalleryMesh(file, base64): fetching is refused on file://
 * but a <script src> is not, so a mesh arrives that way when its shape is opened.
 *
 * URL parameters: open=N opens shape N; full=1 lets the viewer fill the window; selftest=1
 * opens every shape in turn and writes a report into #md-selftest (tests/md_cli/commands/
 * test_view.py reads it: meshes decoded, problems, resources fetched).
 */
(function () {
  'use strict';

  const data = JSON.parse(document.getElementById('md-gallery').textContent);
  const params = new URLSearchParams(window.location.search);
  /** tiles on one page of the grid: a thousand at once would be slow to lay out */
  const PER_PAGE = 60;
  /** decoded meshes kept for going back and forth (each may take megabytes) */
  const KEEP = 12;
  /** where the viewer's camera starts: the thumbnails' first frame (md_cli.gallery.assets) */
  const START_AZIMUTH = (data.azimuth * Math.PI) / 180;
  const START_ELEVATION = (20 * Math.PI) / 180;
  /** md's preview lights (mdcore.render.sheets.PREVIEW_LIGHTS): camera space, length = power */
  const LIGHTS = [
    [-0.35, 0.55, 0.65],
    [0.45, 0.05, 0.3],
    [0.0, -0.3, -0.2],
  ];
  /** console errors, warnings and failed loads: the self-test reports them */
  const problems = [];

  function watchProblems() {
    for (const level of ['error', 'warn']) {
      const original = console[level].bind(console);
      console[level] = (...args) => {
        problems.push(`console.${level}: ${args.join(' ')}`);
        original(...args);
      };
    }
    // capture: a failed <script> or <img> load reaches the window only in that phase
    window.addEventListener(
      'error',
      (event) => {
        const target = event.target;
        const failed = target && target !== window && (target.src || target.href);
        problems.push(failed ? `cannot load ${failed}` : `error: ${event.message}`);
      },
      true,
    );
    window.addEventListener('unhandledrejection', (event) => {
      problems.push(`unhandled: ${event.reason}`);
    });
  }

  function element(tag, properties = {}, ...children) {
    const node = Object.assign(document.createElement(tag), properties);
    node.append(...children);
    return node;
  }

  // --- meshes: <script src> in, GLB decoded, a few kept ---------------------------------

  const arriving = new Map(); // mesh file -> resolve() of the script that brings it
  const decoded = new Map(); // mesh file -> Promise of its geometry, least recent first

  window.mdGalleryMesh = function (file, base64) {
    const resolve = arriving.get(file);
    arriving.delete(file);
    if (resolve) resolve(base64);
  };

  function loadScript(file) {
    return new Promise((resolve, reject) => {
      arriving.set(file, resolve);
      const script = element('script', { src: file });
      script.onerror = () => {
        arriving.delete(file);
        script.remove();
        reject(new Error(`cannot load ${file}`));
      };
      script.onload = () => {
        script.remove(); // its text, the base64 mesh, need not stay in the page
        if (arriving.delete(file)) reject(new Error(`${file} holds no mesh`));
      };
      document.head.append(script);
    });
  }

  function bytesOf(base64) {
    const text = atob(base64);
    const bytes = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) bytes[i] = text.charCodeAt(i);
    return bytes;
  }

  function decode(base64) {
    return new Promise((resolve, reject) => {
      const loader = new THREE.GLTFLoader();
      loader.parse(bytesOf(base64).buffer, '', (gltf) => resolve(geometryOf(gltf.scene)), reject);
    });
  }

  /** The first mesh of a glTF scene as one geometry in world space, with normals. */
  function geometryOf(scene) {
    let geometry = null;
    scene.updateMatrixWorld(true);
    scene.traverse((node) => {
      if (node.isMesh && !geometry) geometry = node.geometry.clone().applyMatrix4(node.matrixWorld);
    });
    if (!geometry) throw new Error('the GLB holds no mesh');
    if (!geometry.attributes.normal) geometry.computeVertexNormals();
    geometry.computeBoundingSphere();
    return geometry;
  }

  function meshOf(file) {
    let geometry = decoded.get(file);
    decoded.delete(file); // set again below: the newest goes last
    if (!geometry) geometry = loadScript(file).then(decode);
    decoded.set(file, geometry);
    while (decoded.size > KEEP) {
      const [oldest, dropped] = decoded.entries().next().value;
      decoded.delete(oldest);
      dropped.then((g) => g.dispose(), () => {});
    }
    return geometry;
  }

  function faceCount(geometry) {
    const index = geometry.index;
    return (index ? index.count : geometry.attributes.position.count) / 3;
  }

  // --- the viewer: one WebGL context, a pane per mesh of the shape ------------------------

  function makeViewer(root) {
    const canvas = root.querySelector('canvas');
    const labels = root.querySelector('.labels');
    const renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
    renderer.setPixelRatio(window.devicePixelRatio);
    const scene = new THREE.Scene();
    scene.background = new THREE.Color(0xf4f5f7);
    const camera = new THREE.PerspectiveCamera(35, 1, 0.01, 100);
    scene.add(camera); // the lights ride on it, so they light the side being looked at
    addLights(camera);
    const controls = new THREE.OrbitControls(camera, canvas);
    controls.enableDamping = true;
    controls.autoRotateSpeed = 4;
    const surface = new THREE.MeshStandardMaterial({
      color: 0xc4cad6,
      roughness: 0.8,
      metalness: 0,
      side: THREE.DoubleSide, // a mesh from anywhere may be wound inside out
      polygonOffset: true, // the wireframe drawn over it stays in front
      polygonOffsetFactor: 1,
      polygonOffsetUnits: 1,
    });
    const wire = new THREE.MeshBasicMaterial({
      color: 0x1f2633,
      wireframe: true,
      transparent: true,
      opacity: 0.35,
    });
    const state = { panes: [], radius: 1, shown: -1 };
    let queued = false;

    function addLights(rig) {
      const sky = new THREE.HemisphereLight(0xffffff, 0x9aa0aa, 1.2);
      sky.layers.enableAll();
      rig.add(sky);
      for (const [x, y, z] of LIGHTS) {
        const light = new THREE.DirectionalLight(0xffffff, 2.2 * Math.hypot(x, y, z));
        light.position.set(x, y, z);
        light.target = new THREE.Object3D(); // at the camera: the light shines along (x, y, z)
        rig.add(light, light.target);
        light.layers.enableAll();
      }
    }

    function render() {
      const width = canvas.clientWidth;
      const height = canvas.clientHeight;
      if (!width || !height) return;
      renderer.setSize(width, height, false);
      const count = Math.max(state.panes.length, 1);
      const paneWidth = width / count;
      camera.aspect = paneWidth / height;
      camera.updateProjectionMatrix();
      renderer.setScissorTest(true);
      for (let i = 0; i < count; i++) {
        renderer.setViewport(i * paneWidth, 0, paneWidth, height);
        renderer.setScissor(i * paneWidth, 0, paneWidth, height);
        camera.layers.set(i + 1); // pane i's meshes are on layer i + 1
        renderer.render(scene, camera);
      }
    }

    function requestRender() {
      if (queued) return;
      queued = true;
      requestAnimationFrame(() => {
        queued = false;
        controls.update(); // damping or turning: it asks for the next frame itself
        render();
      });
    }

    /** Put the camera where the thumbnails start, far enough for the panes' meshes. */
    function frame() {
      const vertical = (camera.fov * Math.PI) / 360;
      const width = canvas.clientWidth / Math.max(state.panes.length, 1);
      const aspect = width / Math.max(canvas.clientHeight, 1) || 1;
      const half = Math.min(vertical, Math.atan(Math.tan(vertical) * aspect));
      const distance = (1.1 * state.radius) / Math.sin(half);
      const e = START_ELEVATION;
      const a = START_AZIMUTH;
      camera.position.set(Math.cos(e) * Math.sin(a), Math.sin(e), Math.cos(e) * Math.cos(a));
      camera.position.multiplyScalar(distance);
      camera.near = distance / 100;
      camera.far = distance * 10;
      controls.target.set(0, 0, 0);
      controls.update();
      requestRender();
    }

    function clear() {
      for (const pane of state.panes) for (const mesh of pane.meshes) scene.remove(mesh);
      state.panes = [];
      labels.replaceChildren();
    }

    /** Show the shape's panes; resolves to the face count of each pane (null: none). */
    async function show(entry, index) {
      state.shown = index;
      const geometries = await Promise.all(
        entry.panes.map((pane) => (pane.mesh ? meshOf(pane.mesh).catch((e) => e) : null)),
      );
      if (state.shown !== index) return null; // another shape was opened meanwhile
      clear();
      state.radius = 1e-6;
      entry.panes.forEach((pane, i) => addPane(pane, i, entry.panes.length, geometries[i]));
      frame();
      return geometries.map((g) => (g && !(g instanceof Error) ? faceCount(g) : null));
    }

    /** Pane i of count: its label, and its mesh (with the wireframe over it) on layer i + 1. */
    function addPane(pane, i, count, geometry) {
      const ok = geometry && !(geometry instanceof Error);
      const note = ok ? '' : geometry ? geometry.message : pane.note || 'no surface';
      const named = count > 1 ? pane.label : ''; // one pane needs no name
      const label = [named, note].filter(Boolean).join(' — ');
      labels.append(element('span', { className: 'label' }, label));
      if (geometry instanceof Error) console.error(`${pane.mesh}: ${geometry.message}`);
      if (!ok) {
        state.panes.push({ meshes: [] });
        return;
      }
      const sphere = geometry.boundingSphere;
      state.radius = Math.max(state.radius, sphere.radius);
      const meshes = [new THREE.Mesh(geometry, surface), new THREE.Mesh(geometry, wire)];
      for (const mesh of meshes) {
        mesh.position.copy(sphere.center).negate(); // each pane turns about its own centre
        mesh.layers.set(i + 1);
        scene.add(mesh);
      }
      meshes[1].visible = root.classList.contains('wire');
      state.panes.push({ meshes });
    }

    function toggle(name, on) {
      root.classList.toggle(name, on);
      if (name === 'wire') {
        for (const pane of state.panes) for (const mesh of pane.meshes.slice(1)) mesh.visible = on;
      }
      if (name === 'flat') {
        surface.flatShading = on;
        surface.needsUpdate = true;
      }
      if (name === 'turn') controls.autoRotate = on;
      requestRender();
    }

    controls.addEventListener('change', requestRender);
    new ResizeObserver(() => requestRender()).observe(canvas);
    return { show, toggle, frame, requestRender };
  }

  // --- the page: header, loss curve, grid, pager, viewer ---------------------------------

  function formatValue(value) {
    if (typeof value !== 'number' || Number.isInteger(value)) return String(value);
    const size = Math.abs(value);
    const exponent = size !== 0 && (size < 1e-2 || size >= 1e5); // chamfers are ~1e-4
    return exponent ? value.toExponential(2) : value.toPrecision(4);
  }

  /** An SVG of the training loss against the step (log scale), from data.loss. */
  function lossCurve(loss) {
    const [width, height, left, bottom] = [640, 200, 58, 28];
    const logs = loss.loss.map((v) => Math.log10(Math.max(v, 1e-12)));
    const [lo, hi] = [Math.floor(Math.min(...logs)), Math.ceil(Math.max(...logs))];
    const last = Math.max(...loss.step, 1);
    const x = (step) => left + ((width - left - 10) * step) / last;
    const y = (log) => 8 + ((height - bottom - 8) * (hi - log)) / Math.max(hi - lo, 1);
    const points = loss.step.map((s, i) => `${x(s).toFixed(1)},${y(logs[i]).toFixed(1)}`);
    const ticks = [];
    for (let p = lo; p <= hi; p++) {
      ticks.push(`<line x1="${left}" x2="${width - 10}" y1="${y(p)}" y2="${y(p)}" class="tick"/>`);
      ticks.push(`<text x="${left - 6}" y="${y(p) + 4}" text-anchor="end">1e${p}</text>`);
    }
    ticks.push(`<text x="${x(0)}" y="${height - 8}">0</text>`);
    ticks.push(`<text x="${x(last)}" y="${height - 8}" text-anchor="end">step ${last}</text>`);
    const svg = `<svg viewBox="0 0 ${width} ${height}" role="img" aria-label="training loss">
      ${ticks.join('')}<polyline points="${points.join(' ')}" class="curve"/></svg>`;
    const figure = element('figure', { className: 'loss' });
    figure.innerHTML = svg; // numbers only: no text of the data goes in here
    figure.append(element('figcaption', {}, 'training loss (metrics.csv)'));
    return figure;
  }

  function tile(entry, index, open) {
    const sprite = element('div', { className: 'sprite' });
    if (entry.thumb) {
      sprite.append(element('img', { src: entry.thumb, alt: entry.title, loading: 'lazy' }));
    } else {
      sprite.append(element('span', { className: 'blank' }, entry.panes[0].note || 'no surface'));
    }
    const caption = element('figcaption', {}, element('b', {}, entry.title), entry.caption);
    const about = { className: 'tile', tabIndex: 0, title: entry.title };
    const figure = element('figure', about, sprite, caption);
    figure.dataset.index = index;
    figure.addEventListener('click', () => open(index));
    figure.addEventListener('keydown', (event) => {
      if (event.key === 'Enter') open(index);
    });
    return figure;
  }

  function fieldsTable(entry) {
    const rows = Object.entries(entry.fields).map(([key, value]) =>
      element('tr', {}, element('th', {}, key), element('td', {}, formatValue(value))),
    );
    return element('table', { className: 'fields' }, element('tbody', {}, ...rows));
  }

  function start() {
    const entries = data.entries;
    const grid = document.getElementById('grid');
    const pager = document.getElementById('pager');
    const root = document.getElementById('viewer');
    const viewer = makeViewer(root);
    const page = { index: 0, count: Math.max(1, Math.ceil(entries.length / PER_PAGE)) };
    let current = -1;

    if (data.loss) document.getElementById('loss').replaceChildren(lossCurve(data.loss));
    const note = document.getElementById('note');
    note.textContent = data.note;
    note.hidden = !data.note;
    document.querySelector('.layout').hidden = entries.length === 0; // a run with no samples
    grid.style.setProperty('--panes', data.panes);
    grid.style.setProperty('--frames', data.frames);

    function showPage(index) {
      page.index = Math.min(Math.max(index, 0), page.count - 1);
      const first = page.index * PER_PAGE;
      const shown = entries.slice(first, first + PER_PAGE);
      grid.replaceChildren(...shown.map((entry, i) => tile(entry, first + i, open)));
      pager.querySelector('.where').textContent = entries.length
        ? `shapes ${first + 1}–${first + shown.length} of ${entries.length}`
        : 'no shapes';
      pager.querySelector('.previous').disabled = page.index === 0;
      pager.querySelector('.next').disabled = page.index === page.count - 1;
      pager.hidden = page.count === 1;
      markCurrent();
    }

    function markCurrent() {
      for (const node of grid.children) {
        node.classList.toggle('current', Number(node.dataset.index) === current);
      }
    }

    function open(index) {
      if (index < 0 || index >= entries.length) return Promise.resolve(null);
      current = index;
      const entry = entries[index];
      if (Math.floor(index / PER_PAGE) !== page.index) showPage(Math.floor(index / PER_PAGE));
      markCurrent();
      root.classList.add('open');
      root.querySelector('.title').textContent = entry.title;
      root.querySelector('.fields').replaceWith(fieldsTable(entry));
      return viewer.show(entry, index);
    }

    pager.querySelector('.previous').onclick = () => showPage(page.index - 1);
    pager.querySelector('.next').onclick = () => showPage(page.index + 1);
    const full = bindViewer(root, viewer, (step) => open(current + step));
    document.addEventListener('keydown', (event) => {
      if (current >= 0 && event.key === 'ArrowLeft') open(current - 1);
      if (current >= 0 && event.key === 'ArrowRight') open(current + 1);
    });

    showPage(0);
    if (params.get('full') === '1') full.click();
    if (params.has('selftest')) return selftest(open);
    if (params.has('open')) open(Number(params.get('open')));
  }

  /** Wire the viewer's buttons and Esc; returns the full-window button. */
  function bindViewer(root, viewer, go) {
    for (const button of root.querySelectorAll('button[data-toggle]')) {
      button.onclick = () => {
        const on = button.getAttribute('aria-pressed') !== 'true';
        button.setAttribute('aria-pressed', String(on));
        if (button.dataset.toggle === 'full') document.body.classList.toggle('full', on);
        else viewer.toggle(button.dataset.toggle, on);
        viewer.requestRender();
      };
    }
    root.querySelector('.reset').onclick = () => viewer.frame();
    root.querySelector('.previous').onclick = () => go(-1);
    root.querySelector('.next').onclick = () => go(1);
    const full = root.querySelector('button[data-toggle="full"]');
    document.addEventListener('keydown', (event) => {
      if (event.key === 'Escape' && document.body.classList.contains('full')) full.click();
    });
    return full;
  }

  /** Open every shape in turn, as a click would; report into #md-selftest. */
  async function selftest(open) {
    const report = { entries: data.entries.length, meshes: 0, decoded: 0, faces: {}, problems };
    for (let i = 0; i < data.entries.length; i++) {
      const counts = await open(i);
      data.entries[i].panes.forEach((pane, p) => {
        if (!pane.mesh) return;
        report.meshes += 1;
        report.faces[pane.mesh] = counts[p];
        if (counts[p] === pane.faces) report.decoded += 1;
      });
    }
    report.resources = performance.getEntriesByType('resource').map((r) => r.name);
    document.body.append(element('pre', { id: 'md-selftest' }, JSON.stringify(report)));
  }

  watchProblems();
  start();
})();
