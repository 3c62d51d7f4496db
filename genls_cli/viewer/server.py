"""The viser server of ``genls view``: splats, training cameras, the query GUI, clean shutdown.

Threads: viser runs its web server in its own thread and GUI callbacks on a pool; every callback
only records what changed and wakes ONE worker thread, which reads the GUI's current values and
does the work (cache, query, colours, export) in order. Rapid changes (a dragged slider)
therefore coalesce into one query with the latest values, and the session is never used from
two threads at once. SIGINT and SIGTERM set an event the main thread waits on; it then stops
viser and the worker and returns (docs/design.md "Errors, outputs and signals").
"""

from __future__ import annotations

import contextlib
import io
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError
from genls_cli.viewer import colors as col
from genls_cli.viewer.frusta import pose_of, vertical_fov, viser_pose, world_up
from genls_cli.viewer.session import AUTO, ViewSession

SPLATS = "/gaussians"
FRUSTUM_SCALE = 0.05  # frustum depth as a fraction of the scene's camera extent


def require_viser() -> None:
    """viser is the optional ``view`` extra: without it, one line saying how to install it."""
    try:
        import viser  # noqa: F401
    except ImportError:
        raise GenlsError("genls view needs viser: pip install 'genls[view]' (or pip install viser)") from None


def check_port(host: str, port: int) -> None:
    """One clean line when ``host:port`` cannot be bound (viser itself would silently move to
    the next free port, and the printed URL would be wrong)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise GenlsError(f"--host {host}: {e.strerror}") from None
    family, kind, proto, _, addr = infos[0]
    s = socket.socket(family, kind, proto)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
        s.bind(addr)
    except OSError as e:
        raise GenlsError(
            f"--port {port}: cannot listen on {host}:{port} ({e.strerror}); "
            "is another server using it? pick another port"
        ) from None
    finally:
        s.close()


@dataclass
class Gui:
    status: object
    texts: object | None = None
    current: object | None = None
    level: object | None = None
    threshold: object | None = None
    mode: object | None = None
    export: object | None = None


class Viewer:
    """A running viewer: ``Viewer(session, ...)`` starts serving; ``url``; ``close()``."""

    def __init__(
        self,
        session: ViewSession,
        host: str = "127.0.0.1",
        port: int = 8080,
        scene=None,
        view: str | None = None,
        threshold: float = 0.5,
        out_dir: Path = Path("view_export"),
        log: Callable[[str], None] = lambda m: None,
    ):
        import viser

        self.session, self.out_dir, self.log = session, Path(out_dir), log
        if port != 0:
            check_port(host, port)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's own URL banner: we print ours
            self.server = viser.ViserServer(host=host, port=port, label="genls view", verbose=False)
        # no share button: it would open a tunnel through viser's public relay
        self.server.gui.configure_theme(show_share_button=False)
        if port != 0 and self.server.get_port() != port:  # taken between the check and the bind
            self.close()
            raise GenlsError(f"--port {port}: {host}:{port} is in use; pick another port")
        self.url = f"http://{host if ':' not in host else f'[{host}]'}:{self.server.get_port()}"
        self._wake = threading.Condition()
        self._todo: set[str] = set()
        self._working = False  # the worker is on an item it has taken off _todo
        self._stop = False
        self._notes: list = []  # "preparing" notifications shown while the cache builds
        self._notes_lock = threading.Lock()
        self.last_error: str | None = None
        sp = session.splats
        self.splats = self.server.scene.add_gaussian_splats(
            SPLATS, centers=sp.centers, covariances=sp.covariances, rgbs=sp.rgbs, opacities=sp.opacities
        )
        if scene is not None:
            self._add_cameras(scene, view)
        self.gui = self._build_gui(threshold)
        self.server.on_client_connect(self._on_connect)
        self._worker = threading.Thread(target=self._work, name="genls-view-worker", daemon=True)
        self._worker.start()
        if session.can_query:
            self.request("cache")

    # ------------------------------------------------------------------------- scene

    def _add_cameras(self, scene, view: str | None) -> None:
        cams = scene.cameras
        centers = np.array([c.center for c in cams])
        extent = float(np.linalg.norm(centers - centers.mean(0), axis=1).max()) if len(cams) > 1 else 1.0
        up = world_up([c.viewmat for c in cams])
        self.server.scene.set_up_direction(tuple(up))
        start = scene.camera(view) if view is not None else cams[0]
        for i, c in enumerate(cams):
            wxyz, pos = viser_pose(c.viewmat)
            self.server.scene.add_camera_frustum(
                f"/cameras/{i:04d}",
                fov=vertical_fov(c.K, c.height),
                aspect=c.width / c.height,
                scale=FRUSTUM_SCALE * max(extent, 1e-3),
                wxyz=tuple(wxyz),
                position=tuple(pos),
                color=(40, 90, 200),
                thickness=1.5,
                thickness_units="screen",
                visible=c is not start,
            )  # seen from inside: a frame
        p = pose_of(start, self.session.cloud.means.mean(0))
        ic = self.server.initial_camera
        ic.position, ic.look_at, ic.up, ic.fov = tuple(p.position), tuple(p.look_at), tuple(p.up), p.fov
        self.start_camera = start

    # ------------------------------------------------------------------------- GUI

    def _build_gui(self, threshold: float) -> Gui:
        g = self.server.gui
        s = self.session
        status = g.add_markdown(self._status_text())
        gui = Gui(status)
        if not s.can_query:
            return gui
        gui.texts = g.add_text("Queries", initial_value="", hint="comma-separated, e.g. red teapot, brown cup")
        gui.current = g.add_dropdown("Current query", options=("(none)",), initial_value="(none)")
        gui.level = g.add_dropdown("Level", options=(AUTO, *s.levels), initial_value=AUTO)
        gui.threshold = g.add_slider("Threshold", min=0.0, max=1.0, step=0.01, initial_value=float(threshold))
        gui.mode = g.add_dropdown(
            "Colour", options=tuple(col.LABELS[m] for m in col.MODES), initial_value=col.LABELS["rgb"]
        )
        gui.export = g.add_button("Export selection", hint=f"PLY + JSON into {self.out_dir}")
        gui.texts.on_update(lambda _: self.request("query"))
        gui.level.on_update(lambda _: self.request("query"))
        gui.threshold.on_update(lambda _: self.request("query"))
        gui.current.on_update(lambda _: self.request("colour"))
        gui.mode.on_update(lambda _: self.request("colour"))
        gui.export.on_click(lambda _: self.request("export"))
        return gui

    def _status_text(self, extra: str = "") -> str:
        s = self.session
        head = f"**{s.ply.name}**: {s.cloud.num:,} Gaussians, {s.splats.num:,} shown"
        if not s.can_query:
            why = "no language latents" if not s.cloud.lang else "pass --ae to query its language field"
            return f"{head}  \nRGB only ({why})."
        return head + (f"  \n{extra}" if extra else "")

    def _say(self, text: str) -> None:
        self.gui.status.content = self._status_text(text)

    def _on_connect(self, client) -> None:
        with self._notes_lock:
            if self.session.can_query and not self.session.cache_ready():
                self._notes.append(
                    client.add_notification("Preparing 3D queries", _BUILDING, loading=True, with_close_button=False)
                )

    # ------------------------------------------------------------------------- worker

    def request(self, what: str) -> None:
        with self._wake:
            self._todo.add(what)
            self._wake.notify()

    def _work(self) -> None:
        while True:
            with self._wake:
                while not self._todo and not self._stop:
                    self._wake.wait()
                if self._stop:
                    return
                todo, self._todo = self._todo, set()
                self._working = True
            try:
                if "cache" in todo:
                    self._build_cache()
                if "query" in todo:
                    self._query()
                if "query" in todo or "colour" in todo:
                    self._recolour()
                if "export" in todo:
                    self._export()
            except GenlsError as e:
                self.last_error = str(e)
                self._say(f"error: {e}")
            except Exception as e:  # a bug must not kill the worker silently
                self.last_error = f"{type(e).__name__}: {e}"
                self._say(f"internal error: {self.last_error}")
                self.log(f"genls view: internal error: {self.last_error}")
            finally:
                with self._wake:
                    self._working = False

    def _build_cache(self) -> None:
        self._say(_BUILDING)
        t = time.perf_counter()
        self.session.ensure_cache()
        dt = time.perf_counter() - t
        with self._notes_lock:  # a client connecting now either saw the cache ready or is in _notes
            for n in self._notes:
                n.title, n.body, n.loading = "3D queries ready", f"feature cache in {dt:.1f} s", False
                n.with_close_button, n.auto_close_seconds = True, 4.0
            self._notes = []
        self.log(f"3D feature cache ready ({dt:.1f} s)")
        self._say("Type a query.")

    def _query(self) -> None:
        g, s = self.gui, self.session
        text = g.texts.value
        if not s.cache_ready():
            self._say(_BUILDING)
        r = s.query(text, g.level.value, float(g.threshold.value))
        if r is None:
            g.current.options, g.current.value = ("(none)",), "(none)"
            self._say("Type a query.")
            return
        opts = tuple(f"{i + 1}: {t}" for i, t in enumerate(r.texts))
        if tuple(g.current.options) != opts:
            g.current.options = opts
            g.current.value = opts[0]
        if g.mode.value == col.LABELS["rgb"]:
            g.mode.value = col.LABELS["relevancy"]  # a query in RGB mode would show nothing
        lines = [
            f"'{sel.text}': {len(sel.index):,} Gaussians at level {sel.level} (max {sel.max_score:.2f})"
            for sel in r.selections
        ]
        self._say("  \n".join(lines) + f"  \nquery: {r.seconds:.2f} s over {s.cloud.num:,} Gaussians")

    def current_index(self) -> int:
        v = self.gui.current.value if self.gui.current is not None else ""
        try:
            return int(str(v).split(":", 1)[0]) - 1
        except ValueError:
            return 0

    def mode(self) -> str:
        label = self.gui.mode.value if self.gui.mode is not None else col.LABELS["rgb"]
        return next(m for m, lab in col.LABELS.items() if lab == label)

    def _recolour(self) -> None:
        self.splats.rgbs = self.session.colors(self.mode(), self.current_index())

    def _export(self) -> None:
        out = self.session.export(self.out_dir)
        files = out["plys"] + [out["json"]]
        self.log("exported " + ", ".join(files))
        self._say("exported " + ", ".join(Path(f).name for f in files) + f" into {self.out_dir}")
        for c in self.server.get_clients().values():
            c.add_notification("Exported", ", ".join(files), auto_close_seconds=6.0)

    # ------------------------------------------------------------------------- lifetime

    def idle(self) -> bool:
        """Nothing queued and nothing being done (a query taken off the queue is not done yet)."""
        with self._wake:
            return not self._todo and not self._working

    def close(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()
        with contextlib.redirect_stdout(sys.stderr):  # viser says "Server stopped" on stdout
            self.server.stop()


_BUILDING = "Building the 3D feature cache (once per field; minutes at a million Gaussians on a CPU)…"


def serve(
    session: ViewSession,
    host: str = "127.0.0.1",
    port: int = 8080,
    scene=None,
    view: str | None = None,
    threshold: float = 0.5,
    out_dir: Path = Path("view_export"),
    open_browser: bool = False,
    on_url: Callable[[str], None] = print,
    log: Callable[[str], None] = lambda m: None,
) -> None:
    """Serve ``session`` until SIGINT or SIGTERM, then stop cleanly."""
    stop = threading.Event()
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        viewer = Viewer(session, host, port, scene, view, threshold, out_dir, log)
        try:
            on_url(viewer.url)
            if open_browser:
                import webbrowser

                webbrowser.open(viewer.url)
            while not stop.wait(0.5):
                pass
            log("stopping")
        finally:
            viewer.close()
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
