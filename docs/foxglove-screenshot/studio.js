// The page's side of Foxglove Studio: what its web app (studio-web) gives the App component,
// kept in memory (an app configuration and a layout store holding docs/foxglove-layout.json as
// layout "amrd", which the page's URL selects with ?layoutId=amrd), and the one data source that
// matters here, the Foxglove WebSocket connection named by ?ds=foxglove-websocket&ds.url=ws://...

class MemoryAppConfiguration {
  constructor(values) {
    this.values = new Map(Object.entries(values));
    this.listeners = new Map();
  }
  get(key) {
    return this.values.get(key);
  }
  async set(key, value) {
    this.values.set(key, value);
    for (const cb of this.listeners.get(key) ?? []) cb(value);
  }
  addChangeListener(key, cb) {
    this.listeners.set(key, [...(this.listeners.get(key) ?? []), cb]);
  }
  removeChangeListener(key, cb) {
    this.listeners.set(key, (this.listeners.get(key) ?? []).filter((x) => x !== cb));
  }
}

class MemoryLayoutStorage {
  constructor(layouts) {
    this.byNamespace = new Map();
    this.initial = layouts;
  }
  spaceOf(namespace) {
    if (!this.byNamespace.has(namespace)) {
      this.byNamespace.set(namespace, new Map(this.initial.map((l) => [l.id, l])));
    }
    return this.byNamespace.get(namespace);
  }
  async list(namespace) {
    return [...this.spaceOf(namespace).values()];
  }
  async get(namespace, id) {
    return this.spaceOf(namespace).get(id);
  }
  async put(namespace, layout) {
    this.spaceOf(namespace).set(layout.id, layout);
    return layout;
  }
  async delete(namespace, id) {
    this.spaceOf(namespace).delete(id);
  }
  async importLayouts() {}
  async migrateUnnamespacedLayouts() {}
}

async function startStudio() {
  const S = window; // the bundle's exports (UMD, no module system on the page)
  const params = new URLSearchParams(window.location.search);
  const layoutUrl = params.get("layoutUrl") ?? "../foxglove-layout.json";
  const data = await (await fetch(layoutUrl)).json();
  const now = new Date().toISOString();
  const layout = {
    id: "amrd",
    name: "amrd",
    permission: "CREATOR_WRITE",
    baseline: { data, savedAt: now },
    working: undefined,
    syncInfo: undefined,
  };
  const appConfiguration = new MemoryAppConfiguration({
    [S.AppSetting.COLOR_SCHEME]: params.get("colorScheme") ?? "light",
    [S.AppSetting.LAUNCH_PREFERENCE]: "web",
    [S.AppSetting.SHOW_OPEN_DIALOG_ON_STARTUP]: false,
    [S.AppSetting.HIDE_SIGN_IN_PROMPT]: true,
    [S.AppSetting.TELEMETRY_ENABLED]: false,
    [S.AppSetting.CRASH_REPORTING_ENABLED]: false,
    [S.AppSetting.UPDATES_ENABLED]: false,
  });
  await S.waitForFonts();
  await S.initI18n();
  const app = window.React.createElement(S.App, {
    deepLinks: [window.location.href],
    dataSources: [new S.FoxgloveWebSocketDataSourceFactory()],
    appConfiguration,
    layoutStorage: new MemoryLayoutStorage([layout]),
    extensionLoaders: [],
    enableLaunchPreferenceScreen: false,
    enableGlobalCss: true,
  });
  window.ReactDOM.render(app, document.getElementById("root"));
}
