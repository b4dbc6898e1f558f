// One helper thread of the CPU path in the threads build (pkg-threads/): nina.js loadNinaThreads starts
// this worker with the page's compiled module and its shared memory; the worker instantiates the same
// package on them, says so, and serves for good (serveAsHelper blocks its event loop; it parks between
// calls). The page's thread posts each large product's second half to it through the shared memory.
//   {glue, module, memory}  ->  {serving: true} | {error}
self.onmessage = async ({ data }) => {
  try {
    const mod = await import(data.glue);
    await mod.default({ module_or_path: data.module, memory: data.memory });
    self.postMessage({ serving: true });
    mod.serveAsHelper();
  } catch (e) {
    self.postMessage({ error: String(e && e.message ? e.message : e) });
  }
};
