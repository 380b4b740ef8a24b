"""A person at a web annotator's page, for tests that run it on a host of its own (a network
namespace): `python tests/web_person.py URL_FILE OUT [SECONDS]`. Waits for the page's URL file,
labels each item it is shown with the robot's prediction, as a person would take the robot's guess,
and writes the ids it labelled to OUT, one per line, as it goes. Stops when the page goes away
(the pipeline is done) or after SECONDS."""

from __future__ import annotations

import json
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

TOKEN_HEADER = "X-Harvestnet-Token"


def call(base: str, token: str, method: str, path: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(base + path, data=data, method=method)
    request.add_header(TOKEN_HEADER, token)
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.loads(response.read())


def main(url_file: Path, out: Path, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not url_file.exists():
        if time.monotonic() > deadline:
            return
        time.sleep(0.2)
    url = url_file.read_text().strip()
    base, token = url.split("/?token=")
    with open(out, "a") as labelled:
        while time.monotonic() < deadline:
            try:
                view = call(base, token, "GET", "/api/next")
            except OSError:
                if not url_file.exists():
                    return  # the page is gone: the annotator stopped
                time.sleep(0.5)  # restarting: its URL file comes back
                url = url_file.read_text().strip() if url_file.exists() else url
                base, token = url.split("/?token=")
                continue
            item = view["item"]
            if item is None:
                time.sleep(0.2)
                continue
            guess = item["prediction"]["label"]
            try:
                call(base, token, "POST", "/api/label", {"item_id": item["id"], "label": guess})
            except urllib.error.HTTPError:
                continue  # labelled meanwhile (another tab), or gone: ask for the next
            labelled.write(item["id"] + "\n")
            labelled.flush()


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3]) if len(sys.argv) > 3 else 600)
