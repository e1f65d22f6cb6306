// Boots the open-source Foxglove Studio web app (the `App` of @foxglove/studio-base) with:
// - the layout served at /layout.json, as the only layout of an in-memory layout store
//   (what "Layout -> Import from file" gives a user, without the file dialog);
// - the data sources a user of the stack needs: a remote .mcap file, a local .mcap file and the
//   Foxglove WebSocket bridge. The data source and the layout come from the page's URL
//   (`?ds=remote-file&ds.url=...&layoutId=t2s`), as in the hosted app.
/* global React, ReactDOM */
(function main() {
  "use strict";
  const studio = self;  // the UMD bundle puts its exports on the global object
  const LAYOUT_ID = "t2s";

  /** Application settings kept in memory (the hosted app keeps them in local storage). */
  class MemoryAppConfiguration {
    constructor(defaults) {
      this.values = new Map(Object.entries(defaults));
      this.listeners = new Map();
    }
    get(key) { return this.values.get(key); }
    async set(key, value) {
      this.values.set(key, value);
      for (const cb of this.listeners.get(key) ?? []) { cb(value); }
    }
    addChangeListener(key, cb) {
      if (!this.listeners.has(key)) { this.listeners.set(key, new Set()); }
      this.listeners.get(key).add(cb);
    }
    removeChangeListener(key, cb) { this.listeners.get(key)?.delete(cb); }
  }

  /** A layout store holding the imported layout, per namespace, in memory. */
  class MemoryLayoutStorage {
    constructor(seed) { this.seed = seed; this.byNamespace = new Map(); }
    ns(namespace) {
      if (!this.byNamespace.has(namespace)) {
        this.byNamespace.set(namespace, new Map([[this.seed.id, structuredClone(this.seed)]]));
      }
      return this.byNamespace.get(namespace);
    }
    async list(namespace) { return [...this.ns(namespace).values()]; }
    async get(namespace, id) { return this.ns(namespace).get(id); }
    async put(namespace, layout) { this.ns(namespace).set(layout.id, layout); return layout; }
    async delete(namespace, id) { this.ns(namespace).delete(id); }
    async importLayouts() {}
  }

  /**
   * This web build offers only the subprotocol `foxglove.websocket.v1`; a foxglove-sdk server
   * (the live bridge) accepts only `foxglove.sdk.v1`, the same messages under a new name, which
   * current Foxglove and Lichtblick releases offer as well. The app's WebSocket runs in a worker:
   * offer both names there and report the connection under the name the app's client expects.
   */
  function offerSdkSubprotocol() {
    const V1 = "foxglove.websocket.v1";
    const SDK = "foxglove.sdk.v1";
    const NativeWorker = self.Worker;
    self.Worker = class extends NativeWorker {
      postMessage(message, ...rest) {
        const protocols = message?.type === "open" ? message.data?.protocols : undefined;
        if (Array.isArray(protocols) && protocols.includes(V1) && !protocols.includes(SDK)) {
          message = { ...message, data: { ...message.data, protocols: [...protocols, SDK] } };
        }
        return super.postMessage(message, ...rest);
      }
      get onmessage() { return super.onmessage; }
      set onmessage(handler) {
        super.onmessage = typeof handler !== "function" ? handler : (event) => {
          if (event.data?.type === "open" && event.data.protocol === SDK) {
            handler({ data: { ...event.data, protocol: V1 } });
          } else {
            handler(event);
          }
        };
      }
    };
  }

  async function boot() {
    if (new URLSearchParams(window.location.search).get("ds") === "foxglove-websocket") {
      offerSdkSubprotocol();
    }
    const response = await fetch("/layout.json");
    if (!response.ok) { throw new Error(`layout: HTTP ${response.status}`); }
    const data = await response.json();
    const now = new Date().toISOString();
    const layout = {
      id: LAYOUT_ID,
      name: "t2s",
      permission: "CREATOR_WRITE",
      baseline: { data, savedAt: now },
      working: undefined,
      syncInfo: undefined,
    };
    await studio.initI18n();
    const dataSources = [
      new studio.RemoteDataSourceFactory(),
      new studio.McapLocalDataSourceFactory(),
      new studio.FoxgloveWebSocketDataSourceFactory(),
    ];
    const app = React.createElement(studio.App, {
      deepLinks: [window.location.href],
      appConfiguration: new MemoryAppConfiguration({
        [studio.AppSetting.SHOW_DEBUG_PANELS]: false,
        [studio.AppSetting.COLOR_SCHEME]: "dark",
      }),
      dataSources,
      layoutStorage: new MemoryLayoutStorage(layout),
      extensionLoaders: [],
      enableLaunchPreferenceScreen: false,
      enableGlobalCss: true,
    });
    ReactDOM.render(app, document.getElementById("root"));
    window.t2sBooted = true;
  }

  boot().catch((error) => {
    window.t2sBootError = String(error && error.stack ? error.stack : error);
    console.error(window.t2sBootError);
  });
})();
