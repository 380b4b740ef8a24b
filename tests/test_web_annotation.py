"""The annotator's web mode: the desk and its server over real HTTP, the page in a real headless
Chromium, and the mode through the launcher until a round is labelled by "a person"."""

import json
import logging
import os
import re
import socket
import stat
import struct
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
from conftest import ROOT, start_launcher, wait_for
from pydantic import ValidationError

from harvestnet import scenario, topology
from harvestnet.images import decode_image, encode_image
from harvestnet.stages.annotator import Params, class_names
from harvestnet.stages.web_annotation import (
    GRID_ITEMS,
    TOKEN_HEADER,
    WORKERS,
    LabelDesk,
    Offered,
    RoundProgress,
    WebServer,
)
from harvestnet.storage import layout
from harvestnet.storage.dataset import Dataset, content_hash

TOKEN = "test-token-0123456789"
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def item_msg(
    seed: int, *, round_index: int = 0, predicted: int = 3, fmt: str = "png", side: int = 32
) -> dict:
    """An Item message as the uploader sends it, with the prediction the cache kept."""
    rgb = np.random.default_rng(seed).integers(0, 256, size=(side, side, 3), dtype=np.uint8)
    image = encode_image(rgb, fmt)
    confidences = [0.1, 0.1, 0.1, 0.1]
    confidences[predicted] = 0.7
    return {
        "robot": "local",
        "sampler": "sampler",
        "round": round_index,
        "item_id": content_hash(image),
        "image": image,
        "format": fmt,
        "shape": list(rgb.shape),
        "truth": None,
        "prediction": {"label": predicted, "confidences": confidences, "model_version": 2},
    }


def camera_item(rgb: np.ndarray) -> dict:
    """An Item of a camera frame: a JPEG at its full size."""
    image = encode_image(rgb, "jpeg")
    return {
        **item_msg(0),
        "image": image,
        "item_id": content_hash(image),
        "format": "jpeg",
        "shape": list(rgb.shape),
    }


@pytest.fixture
def desk(tmp_path):
    desk = LabelDesk(Dataset(tmp_path / "dataset.sqlite", any_thread=True), scenario.CLASSES)
    yield desk
    desk.close()


@pytest.fixture
def server(desk):
    web = WebServer(desk, host="127.0.0.1", port=0, token=TOKEN, log=logging.getLogger("test"))
    web.start()
    yield web
    web.close()


def call(
    base: str,
    method: str,
    path: str,
    body=None,
    *,
    token: str | None = TOKEN,
    raw: bytes | None = None,
):
    """(status, decoded JSON or raw bytes) of one request; the token travels as the header."""
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    request = urllib.request.Request(base + path, data=data, method=method)
    if token is not None:
        request.add_header(TOKEN_HEADER, token)
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            status, content, kind = (
                response.status,
                response.read(),
                response.headers["Content-Type"],
            )
    except urllib.error.HTTPError as exc:
        status, content, kind = exc.code, exc.read(), exc.headers["Content-Type"]
    return status, json.loads(content) if kind == "application/json" else content


def base_of(server: WebServer) -> str:
    return f"http://127.0.0.1:{server.port}"


def stored(path, item_id):
    db = Dataset(path)
    try:
        row = db._db.execute(
            "SELECT label, annotator, round FROM items WHERE id = ?", (item_id,)
        ).fetchone()
        return row, db.version(), db.count()
    finally:
        db.close()


# ---- the desk and its server over real HTTP ----


def test_every_request_needs_the_token(server, desk):
    desk.offer(item_msg(0))
    base = base_of(server)
    for method, path, body in (
        ("GET", "/", None),
        ("GET", "/api/next", None),
        ("GET", f"/api/image/{item_msg(0)['item_id']}", None),
        ("POST", "/api/label", {"item_id": item_msg(0)["item_id"], "label": 1}),
        ("POST", "/api/undo", {}),
    ):
        for token in (None, "", "test-token-0123456788", TOKEN + "x"):
            status, payload = call(base, method, path, body, token=token)
            assert status == 403, (method, path, token)
            assert "token" in payload["error"]
    assert desk.progress() == {"labelled": 0, "waiting": 1}, "no refused request changed anything"
    # the token as the query parameter (how the page itself is opened), or as the header
    status, page = call(base, "GET", f"/?token={TOKEN}", token=None)
    assert status == 200 and b"HarvestNet annotator" in page
    assert call(base, "GET", "/api/next")[0] == 200
    assert call(base, "GET", "/api/next?token=wrong-token-0123456789", token=None)[0] == 403


def test_a_label_is_stored_as_it_is_given_and_handed_to_the_stage(server, desk, tmp_path):
    first, second = item_msg(0, predicted=3), item_msg(1, predicted=0, round_index=1)
    assert [desk.offer(m) for m in (first, second, first)] == [
        Offered.QUEUED,
        Offered.QUEUED,
        Offered.ALREADY_WAITING,
    ]
    base = base_of(server)
    status, view = call(base, "GET", "/api/next")
    assert status == 200
    assert view["item"]["id"] == first["item_id"] and view["item"]["stored_label"] is None
    assert view["item"]["prediction"] == {
        "label": 3,
        "name": "road_work",
        "confidence": pytest.approx(0.7),
        "model_version": 2,
    }
    assert [(c["name"], c["key"]) for c in view["classes"]] == [
        ("road", "0"),
        ("vehicle", "1"),
        ("pedestrian", "2"),
        ("road_work", "3"),
    ], "class i's key is its index, as the model and the export number it"
    assert view["progress"] == {"labelled": 0, "waiting": 2} and not view["can_undo"]
    status, image = call(base, "GET", f"/api/image/{first['item_id']}")
    assert status == 200 and image == first["image"]

    status, answer = call(base, "POST", "/api/label", {"item_id": first["item_id"], "label": 1})
    assert status == 200 and answer["progress"] == {"labelled": 1, "waiting": 1}
    (label, annotator, round_index), _, _ = stored(tmp_path / "dataset.sqlite", first["item_id"])
    assert (label, annotator, round_index) == (1, "web", 0), "in the dataset before the answer came"
    assert call(base, "GET", "/api/next")[1]["item"]["id"] == second["item_id"]
    taken = desk.take_stored()
    assert [(s.item_id, s.label, s.inserted, s.relabelled) for s in taken] == [
        (first["item_id"], 1, True, False)
    ]
    assert desk.take_stored() == []
    # a resend of what is stored now is acknowledged as a duplicate, never queued again
    assert desk.offer(first) is Offered.ALREADY_STORED


def test_undo_puts_the_item_back_first_and_its_next_label_replaces_the_stored_one(
    server, desk, tmp_path
):
    first, second = item_msg(0), item_msg(1)
    desk.offer(first), desk.offer(second)
    base = base_of(server)
    assert call(base, "POST", "/api/label", {"item_id": first["item_id"], "label": 1})[0] == 200
    _, version, size = stored(tmp_path / "dataset.sqlite", first["item_id"])

    status, answer = call(base, "POST", "/api/undo", {})
    assert status == 200 and answer["item_id"] == first["item_id"]
    view = call(base, "GET", "/api/next")[1]
    assert view["item"]["id"] == first["item_id"] and view["item"]["stored_label"] == 1
    assert view["progress"] == {"labelled": 0, "waiting": 2}

    assert call(base, "POST", "/api/label", {"item_id": first["item_id"], "label": 3})[0] == 200
    (label, annotator, _), new_version, new_size = stored(
        tmp_path / "dataset.sqlite", first["item_id"]
    )
    assert (label, new_size) == (3, size), "replaced, not added"
    assert new_version > version, "the trainer must see the dataset changed"
    assert [(s.label, s.relabelled) for s in desk.take_stored()] == [(1, False), (3, True)]
    assert call(base, "POST", "/api/undo", {})[0] == 200  # undo goes back more than one label too


def test_skip_sends_the_item_to_the_back_of_the_queue(server, desk):
    items = [item_msg(i) for i in range(3)]
    for msg in items:
        desk.offer(msg)
    base = base_of(server)
    status, answer = call(base, "POST", "/api/skip", {"item_id": items[0]["item_id"]})
    assert status == 200 and answer["progress"] == {"labelled": 0, "waiting": 3}
    assert desk.waiting_ids() == [items[1]["item_id"], items[2]["item_id"], items[0]["item_id"]]
    assert call(base, "GET", "/api/next")[1]["item"]["id"] == items[1]["item_id"]
    assert desk.take_stored() == [], "a skip stores nothing"
    assert call(base, "POST", "/api/skip", {"item_id": "f" * 64})[0] == 404


def test_small_images_come_as_a_grid_of_the_items_that_wait(tmp_path):
    desk = LabelDesk(Dataset(tmp_path / "dataset.sqlite", any_thread=True), scenario.CLASSES)
    # as the uploader sends a cache's PNGs: without a shape (the page reads it off the header)
    thumbnails = [item_msg(i) | {"shape": []} for i in range(GRID_ITEMS + 5)]
    for msg in thumbnails:
        desk.offer(msg)
    grid = desk.next()["grid"]
    assert [g["id"] for g in grid] == [m["item_id"] for m in thumbnails[:GRID_ITEMS]]
    assert grid[0] == desk.next()["item"], "the head leads the grid"
    assert grid[0]["shape"] == [32, 32, 3]
    assert grid[1]["prediction"]["name"] == "road_work"
    desk.close()

    desk = LabelDesk(Dataset(tmp_path / "frames.sqlite", any_thread=True), scenario.CLASSES)
    desk.offer(camera_item(np.zeros((720, 1280, 3), np.uint8)))
    assert desk.next()["item"] is not None and desk.next()["grid"] == [], "a frame is shown alone"
    desk.close()


def test_the_page_shows_each_open_rounds_progress_and_time_left(desk):
    desk.set_rounds([RoundProgress(3, 40, 28, time.monotonic() + 125.4), RoundProgress(4, 9, 9)])
    assert desk.next()["rounds"] == [
        {"round": 3, "items": 40, "to_go": 28, "seconds_left": 125},
        {"round": 4, "items": 9, "to_go": 9, "seconds_left": None},
    ]
    desk.set_rounds([RoundProgress(3, 40, 28, time.monotonic() - 5)])
    assert desk.next()["rounds"][0]["seconds_left"] == 0, "past the deadline: none left, not less"


def test_bad_requests_get_a_clear_4xx_and_the_server_goes_on(server, desk):
    msg = item_msg(0)
    desk.offer(msg)
    base = base_of(server)
    cases = [
        (
            "POST",
            "/api/label",
            {"item_id": msg["item_id"], "label": 4},
            400,
            "class index from 0 to 3",
        ),
        ("POST", "/api/label", {"item_id": msg["item_id"], "label": "road"}, 400, "class index"),
        ("POST", "/api/label", {"item_id": msg["item_id"], "label": True}, 400, "class index"),
        ("POST", "/api/label", {"item_id": msg["item_id"]}, 400, "class index"),
        ("POST", "/api/label", {"item_id": "f" * 64, "label": 0}, 404, "not waiting"),
        ("POST", "/api/label", [msg["item_id"], 0], 400, "JSON object"),
        ("POST", "/api/undo", {}, 409, "nothing to undo"),
        ("GET", "/api/image/nope", None, 404, "not waiting"),
        ("GET", "/api/other", None, 404, "no such page"),
        ("POST", "/api/next", {}, 404, "no such endpoint"),
    ]
    for method, path, body, expected, message in cases:
        status, payload = call(base, method, path, body)
        assert (status, message in payload["error"]) == (expected, True), (path, body, payload)
    status, payload = call(base, "POST", "/api/label", raw=b"{not json")
    assert status == 400 and "not JSON" in payload["error"]
    status, payload = call(base, "POST", "/api/label", raw=b"[" * 7000 + b"]" * 7000)
    assert status == 400 and "nested too deep" in payload["error"], "not a 500"
    assert desk.progress() == {"labelled": 0, "waiting": 1}
    assert call(base, "POST", "/api/label", {"item_id": msg["item_id"], "label": 0})[0] == 200


def test_stalled_and_aborted_clients_cannot_pile_up_threads_or_tracebacks(desk, caplog):
    """Each connection that sends nothing is let go after the request timeout; past WORKERS at
    once a connection gets 503 at once; a client that resets mid-request is one short line."""
    log = logging.getLogger("web-test")
    web = WebServer(desk, host="127.0.0.1", port=0, token=TOKEN, log=log, request_timeout_s=1.0)
    web.start()
    base, address = base_of(web), ("127.0.0.1", web.port)
    threads = threading.active_count()
    stalled = []
    try:
        with caplog.at_level(logging.INFO, logger="web-test"):
            for _ in range(WORKERS + 40):  # half a request each, then silence
                s = socket.create_connection(address)
                s.sendall(b"POST /api/label HTTP/1.1\r\nContent-Length: 100\r\n")
                stalled.append(s)
            time.sleep(0.3)
            assert threading.active_count() <= threads + WORKERS, "one thread per request, bounded"
            extra = socket.create_connection(address)
            extra.settimeout(5)
            assert extra.recv(4096).startswith(b"HTTP/1.1 503 "), "busy: said at once"
            extra.close()
            # a few clients that reset the connection in the middle of their request
            for _ in range(5):
                s = socket.create_connection(address)
                s.sendall(b"GET /api/next?token=" + TOKEN.encode() + b" HTTP/1.1\r\n")
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                s.close()  # an RST, not a FIN
            assert wait_for(lambda: threading.active_count() <= threads + 1, timeout=10), (
                "each stalled connection timed out and its thread ended"
            )
            assert call(base, "GET", "/api/next")[0] == 200, "and the page is served again"
            assert call(base, "GET", "/api/next", token="wrong-token-0123456789")[0] == 403
    finally:
        for s in stalled:
            s.close()
        web.close()
    assert not [r for r in caplog.records if r.exc_info], "no traceback for a client's doing"
    assert all(len(r.getMessage()) < 200 for r in caplog.records)
    refused = [r.getMessage() for r in caplog.records if "refused GET" in r.getMessage()]
    assert refused == [
        "web annotator: refused GET /api/next from 127.0.0.1: missing or wrong token: open the "
        "URL the annotator wrote to its .url file"
    ]
    assert any("requests at once already" in r.getMessage() for r in caplog.records)


def test_raw_images_are_served_as_png(server, desk):
    msg = item_msg(5, fmt="raw")
    desk.offer(msg)
    status, png = call(base_of(server), "GET", f"/api/image/{msg['item_id']}")
    assert status == 200
    assert np.array_equal(
        decode_image(png, "png"), decode_image(msg["image"], "raw", tuple(msg["shape"]))
    )


def test_without_class_names_the_classes_are_numbers(tmp_path):
    desk = LabelDesk(Dataset(tmp_path / "dataset.sqlite", any_thread=True), None)
    desk.offer(item_msg(0, predicted=2))
    view = desk.next()
    assert [c["name"] for c in view["classes"]] == ["0", "1", "2", "3"]
    assert view["item"]["prediction"]["name"] == "2"
    desk.close()


def test_relabel_grows_the_version_even_for_the_newest_item(tmp_path):
    db = Dataset(tmp_path / "dataset.sqlite")
    ids = [
        db.add(
            image=item_msg(i)["image"],
            image_format="png",
            label=0,
            round_index=0,
            robot="r",
            annotator="web",
        )[0]
        for i in range(3)
    ]
    version = db.version()
    assert (
        db.relabel(ids[-1], 2, annotator="web") is True
    )  # the newest row: delete + insert would reuse its seq
    assert db.version() == version + 1 and db.count() == 3
    assert db.labels(ids) == {ids[0]: 0, ids[1]: 0, ids[2]: 2}
    assert db.relabel(ids[0], 0, annotator="web") is False and db.version() == version + 1
    with pytest.raises(KeyError, match="no item"):
        db.relabel("0" * 64, 1, annotator="web")
    db.add_test_set(np.zeros((1, 4, 4, 3), np.uint8), np.array([1]))
    test_id = db._db.execute("SELECT id FROM items WHERE split = 'test'").fetchone()[0]
    with pytest.raises(ValueError, match="test set"):
        db.relabel(test_id, 0, annotator="web")
    db.close()


def test_web_params_are_checked():
    assert Params(mode="web").host == "127.0.0.1"
    with pytest.raises(ValidationError, match="at least 16 characters"):
        Params(mode="web", token="short")
    with pytest.raises(ValidationError, match="at least 16 characters"):
        Params(mode="web", token="has spaces in it, see")
    with pytest.raises(ValidationError, match="only mode: web serves a page"):
        Params(mode="ground_truth", port=8080)


def test_class_names_come_from_the_topology():
    assert class_names(topology.load(ROOT / "topology.yaml")) == scenario.CLASSES


# ---- the page in a real headless browser ----


@pytest.fixture
def browser(tmp_path):
    if not (os.access(CHROMIUM, os.X_OK) and os.access(CHROMEDRIVER, os.X_OK)):
        pytest.skip(
            f"needs Debian's chromium and chromium-driver ({CHROMIUM}, {CHROMEDRIVER}); .ci/run installs them"
        )
    webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (the test extra)")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
        "--window-size=1000,900",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    yield driver
    driver.quit()


def test_a_person_labels_in_the_browser_with_keys_clicks_and_undo(server, desk, browser, tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    # over GRID_SIDE: one image at a time, large
    items = [item_msg(i, predicted=p, side=160) for i, p in enumerate((3, 1, 0, 2, 2))]
    for msg in items:
        desk.offer(msg)
    desk.set_rounds([RoundProgress(0, 5, 5, time.monotonic() + 300)])
    wait = WebDriverWait(browser, 15)
    browser.set_window_size(800, 600)  # a laptop's small window: every control stays on screen
    browser.get(server.url)
    image_loaded = "const i = document.getElementById('image'); return !i.hidden && i.complete && i.naturalWidth"
    wait.until(lambda d: d.execute_script(image_loaded) == 160)
    assert items[0]["item_id"] in browser.find_element(By.ID, "image").get_attribute("src")
    assert (
        browser.find_element(By.ID, "prediction").text == "Robot says road_work (70.0 % confident)"
    )
    assert browser.find_element(By.ID, "progress").text == "0 labelled here \u00b7 5 waiting"
    assert re.fullmatch(
        r"round 0: 5 of 5 to go \u00b7 [45]:\d\d left", browser.find_element(By.ID, "rounds").text
    )
    buttons = browser.find_elements(By.CSS_SELECTOR, "#classes button")
    # each button shows its key, then the class name: class i's key is i
    assert [(b.find_element(By.TAG_NAME, "kbd").text, b.text) for b in buttons] == [
        ("0", "0road"),
        ("1", "1vehicle"),
        ("2", "2pedestrian"),
        ("3", "3road_work"),
    ]
    on_screen = (
        "const r = arguments[0].getBoundingClientRect();"
        "return r.top >= 0 && r.bottom <= innerHeight && r.right <= innerWidth"
    )
    for control in [*buttons, *browser.find_elements(By.CSS_SELECTOR, "header button")]:
        assert browser.execute_script(on_screen, control), control.text
    body = browser.find_element(By.TAG_NAME, "body")
    db_path = tmp_path / "dataset.sqlite"

    def label_of(msg):
        row = stored(db_path, msg["item_id"])[0]
        return None if row is None else row[0]

    def showing(msg):
        return lambda d: msg["item_id"] in d.find_element(By.ID, "image").get_attribute("src")

    body.send_keys("1")  # the key of "vehicle", class 1
    wait.until(showing(items[1]))
    assert label_of(items[0]) == 1
    assert browser.find_element(By.ID, "prediction").text == "Robot says vehicle (70.0 % confident)"

    buttons[3].click()  # road_work, with the mouse
    wait.until(showing(items[2]))
    assert label_of(items[1]) == 3
    wait.until(
        lambda d: d.find_element(By.ID, "progress").text == "2 labelled here \u00b7 3 waiting"
    )

    body.send_keys("u")  # undo: the last labelled item comes back, with what it was labelled
    wait.until(showing(items[1]))
    assert "you had labelled it road_work" in browser.find_element(By.ID, "meta").text
    assert browser.find_element(By.ID, "progress").text == "1 labelled here \u00b7 4 waiting"
    body.send_keys("0")  # relabelled: road
    wait.until(showing(items[2]))
    assert label_of(items[1]) == 0

    body.send_keys(Keys.ENTER)  # the robot's guess (road) taken as it is
    wait.until(showing(items[3]))
    assert label_of(items[2]) == 0
    body.send_keys(Keys.SPACE)  # unsure: skipped to the back, nothing stored
    wait.until(showing(items[4]))
    assert label_of(items[3]) is None and desk.waiting_ids()[-1] == items[3]["item_id"]

    body.send_keys("?")
    help_box = browser.find_element(By.ID, "help")
    wait.until(lambda d: help_box.is_displayed())
    assert "accept the robot's prediction" in help_box.text and "skip" in help_box.text
    body.send_keys("2")  # keys do nothing while the help is open
    body.send_keys(Keys.ESCAPE)
    wait.until(lambda d: not help_box.is_displayed())
    assert label_of(items[4]) is None

    body.send_keys("2")
    wait.until(showing(items[3]))  # the skipped one comes round again
    body.send_keys("2")
    wait.until(lambda d: d.find_element(By.ID, "empty").is_displayed())
    assert "Nothing waiting" in browser.find_element(By.ID, "empty").text
    assert browser.find_element(By.ID, "progress").text == "5 labelled here \u00b7 0 waiting"
    assert [label_of(m) for m in items] == [1, 0, 0, 2, 2]
    assert stored(db_path, items[0]["item_id"])[2] == 5, "five items, relabelled in place"


def test_thumbnails_are_labelled_in_a_grid_a_selection_at_once(server, desk, browser, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    # 32 x 32: a GTSRB-sized thumbnail, without a shape, as the uploader sends a cache's PNGs
    items = [item_msg(i, predicted=i % 4) | {"shape": []} for i in range(8)]
    for msg in items:
        desk.offer(msg)
    wait = WebDriverWait(browser, 15)
    browser.get(server.url)
    cells = "return [...document.querySelectorAll('#grid figure')].map(f => f.dataset.id)"
    wait.until(lambda d: d.execute_script(cells) == [m["item_id"] for m in items])
    loaded = "return [...document.querySelectorAll('#grid img')].every(i => i.complete && i.naturalWidth == 32)"
    wait.until(lambda d: d.execute_script(loaded))
    assert not browser.find_element(By.ID, "image").is_displayed()

    def figure(msg):
        return browser.find_element(By.CSS_SELECTOR, f"figure[data-id='{msg['item_id']}']")

    assert "current" in figure(items[0]).get_attribute("class")
    assert figure(items[3]).text == "road_work"  # each thumbnail's caption: the robot's guess
    db_path = tmp_path / "dataset.sqlite"

    def label_of(msg):
        row = stored(db_path, msg["item_id"])[0]
        return None if row is None else row[0]

    def waiting():
        return lambda d: d.execute_script(cells) == desk.waiting_ids()

    body = browser.find_element(By.TAG_NAME, "body")
    body.send_keys("3")  # no selection: the current (first) one
    wait.until(lambda d: label_of(items[0]) == 3)
    wait.until(waiting())
    figure(items[2]).click()
    figure(items[5]).click()
    assert "2 selected" in browser.find_element(By.ID, "meta").text
    body.send_keys("1")  # both at once
    wait.until(lambda d: label_of(items[2]) == 1 and label_of(items[5]) == 1)
    wait.until(waiting())
    assert label_of(items[1]) is None
    figure(items[3]).click()
    ActionChains(browser).key_down(Keys.SHIFT).click(figure(items[6])).key_up(Keys.SHIFT).perform()
    assert "3 selected" in browser.find_element(By.ID, "meta").text  # 3, 4 and 6 (5 is labelled)
    body.send_keys(Keys.ENTER)  # each takes its own prediction
    wait.until(lambda d: [label_of(items[i]) for i in (3, 4, 6)] == [3, 0, 2])
    wait.until(waiting())
    assert desk.waiting_ids() == [items[1]["item_id"], items[7]["item_id"]]


def test_a_camera_frame_is_shown_at_its_full_size(server, desk, browser):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    rgb = cv2.resize(np.random.default_rng(0).integers(0, 256, (9, 16, 3), np.uint8), (1280, 720))
    desk.offer(camera_item(rgb))
    browser.get(server.url)
    loaded = "const i = document.getElementById('image'); return i.complete && i.naturalWidth"
    WebDriverWait(browser, 15).until(lambda d: d.execute_script(loaded) == 1280)
    shown = browser.find_element(By.ID, "image")
    assert shown.value_of_css_property("image-rendering") != "pixelated"  # shrunk smoothly
    assert shown.size["width"] > 1.5 * shown.size["height"]  # a 16:9 box, not a square


# ---- the mode through the launcher ----


@pytest.mark.integration
def test_web_mode_labels_a_round_through_the_pipeline(tmp_path, router_endpoint):
    run_root = tmp_path / "run"
    overrides = [
        f"storage.root={run_root}",
        f"zenoh.router.listen=[{router_endpoint}]",
        "rounds.count=1",
        "rounds.frames_per_round=200",
        "stages.sampler.params.policy=random",
        "stages.sampler.params.cache_size=4",
        "stages.trainer.params.epochs_bootstrap=2",
        "stages.trainer.params.epochs=1",
        "stages.trainer.params.bootstrap_per_class=30",
        "stages.trainer.params.test_per_class=20",
        "stages.annotator.params.mode=web",
        f"stages.annotator.params.token={TOKEN}",
    ]
    launcher = start_launcher("topology.yaml", overrides=overrides)
    url_file = run_root / "cloud" / "annotator.url"
    labelled = []
    try:
        assert wait_for(url_file.exists, timeout=60), "the annotator wrote no URL file"
        assert stat.S_IMODE(url_file.stat().st_mode) == 0o600
        url = url_file.read_text().strip()
        assert url.startswith("http://127.0.0.1:") and url.endswith(f"/?token={TOKEN}")
        base = url.split("/?")[0]
        # the person starts when the console says the round's items await labels, and where:
        # the URL, never its token
        launcher.expect(f"round 0: 4 of 4 items await labels at {base}/ ", timeout=150)
        deadline = time.monotonic() + 150
        while launcher.proc.poll() is None and time.monotonic() < deadline:
            try:
                view = call(base, "GET", "/api/next")[1]
            except OSError:  # the pipeline is done and the annotator has stopped serving
                break
            if view["item"] is None:
                time.sleep(0.2)
                continue
            guess = view["item"]["prediction"][
                "label"
            ]  # the robot's guess, taken as the person's label
            assert (
                call(base, "POST", "/api/label", {"item_id": view["item"]["id"], "label": guess})[0]
                == 200
            )
            labelled.append((view["item"]["id"], guess))
        code = launcher.wait(timeout=60)
    finally:
        launcher.kill()
    out = launcher.out
    assert code == 0, out[-4000:]
    assert len(labelled) == 4, out[-4000:]
    assert "round 0 from local/sampler labelled: 4 items" in out
    assert TOKEN not in out
    assert not url_file.exists(), "the URL is removed once the page is gone"
    db = Dataset(layout.database_path(run_root))
    rows = db._db.execute("SELECT id, label, annotator FROM items WHERE round >= 0").fetchall()
    db.close()
    assert sorted(rows) == sorted((item_id, label, "web:annotator") for item_id, label in labelled)
    cache = layout.round_cache_path(layout.cache_dir(run_root, "local"), "sampler", 0)
    assert layout.uploaded_path(cache).exists()
