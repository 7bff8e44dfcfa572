// The 3D view of the room's mechanism (viser, through the app's relay at /view/{room}/), embedded
// in a page. Clicking a bell there selects it: the server sends every page of the room
// {"type": "select", "bell": N}.
import { roomOf, token } from "./connection.js";

export function embedView(container, { room = roomOf(), token: tok = token(), title } = {}) {
  const frame = document.createElement("iframe");
  frame.className = "view3d";
  frame.title = title || "3D view of the bells and their action";
  frame.src = `/view/${encodeURIComponent(room)}/?token=${encodeURIComponent(tok)}`;
  frame.setAttribute("allow", "fullscreen");
  container.replaceChildren(frame);
  return frame;
}
