// A page's first form (issue 5 brings the full pages): who and where, and the strikes heard.
import { connect } from "./connection.js";

const status = document.getElementById("status");
const list = document.getElementById("strikes");
connect({
  welcome: (m) => { status.textContent = `${m.role} in room ${m.room}: ${m.instrument.name}`; },
  strike: (m) => {
    const item = document.createElement("li");
    item.textContent = `bell ${m.bell} at ${m.t.toFixed(3)} s, ${m.velocity_m_s.toFixed(2)} m/s`;
    list.prepend(item);
  },
  closed: (e) => { status.textContent = `closed: ${e.reason || e.code}`; },
});
