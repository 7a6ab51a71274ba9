// Studio 1.48 asks for the protocol's first name, "foxglove.websocket.v1"; foxglove-sdk servers
// (amrd view) answer only to its current name, "foxglove.sdk.v1": the same protocol renamed
// (Foxglove's stated position; Lichtblick and Flora accept both names since). Offer the new name
// too and report the old one back, since the client checks that it got the name it asked for.
// Runs in the page and in Studio's WebSocket worker (shoot.mjs puts it before each bundle chunk).
(function aliasFoxgloveSubprotocol(scope) {
  if (scope.__foxgloveSdkAlias) return;
  scope.__foxgloveSdkAlias = true;
  const Native = scope.WebSocket;
  class FoxgloveSdkWebSocket extends Native {
    constructor(url, protocols) {
      const asked = protocols === undefined ? [] : [].concat(protocols);
      super(url, asked.flatMap((p) => (p === "foxglove.websocket.v1" ? ["foxglove.sdk.v1", p] : [p])));
      this.asked = asked;
    }
    get protocol() {
      const got = super.protocol;
      return got === "foxglove.sdk.v1" && this.asked.includes("foxglove.websocket.v1") ? "foxglove.websocket.v1" : got;
    }
  }
  scope.WebSocket = FoxgloveSdkWebSocket;
})(self);
