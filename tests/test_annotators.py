"""Several annotators label one harvest (two people at two web pages, each annotator stage on a host
of its own), through one cloud database: each item waits on one page at a time, a label is stored
once, and a cache counts as labelled when all its items are in, whoever labelled them. In each
engine: a SQLite file, and a real PostgreSQL server."""

import time

import pytest
import yaml
from conftest import ROOT

from harvestnet.stages.testing import StageKit, image, make
from harvestnet.storage.claims import Claims
from harvestnet.storage.dataset import Dataset, content_hash


def two_annotators(where) -> dict:
    """The default topology with a second web annotator beside the first, both heard by the
    uploader and the trainer."""
    topo = yaml.safe_load((ROOT / "topology.yaml").read_text())
    stages = topo["stages"]
    stages["annotator"]["params"] = {"mode": "web"}
    stages["annotator-2"] = {
        "kind": "annotator",
        "params": {"mode": "web"},
        "inputs": dict(stages["annotator"]["inputs"]),
    }
    stages["uploader"]["inputs"]["acks"] = ["annotator.acks", "annotator-2.acks"]
    stages["trainer"]["inputs"]["labelled"] = ["annotator.labelled", "annotator-2.labelled"]
    if isinstance(where, str):
        topo["storage"] = {"database": where}
    return topo


def items(n: int) -> list[dict]:
    pngs = [image(i) for i in range(n)]
    return [make.item(item_id=content_hash(png), image=png, truth=None) for png in pngs]


@pytest.fixture
def annotators(new_database, tmp_path):
    where = new_database()
    kits = [
        StageKit(two_annotators(where), name, tmp_path) for name in ("annotator", "annotator-2")
    ]
    for kit in kits:
        kit.start()
        kit.stage.WATCH_S = 0.0  # look for the other's labels at every tick
    yield kits, kits[0].topo.cloud_database  # SQLite: the file under the storage root
    for kit in kits:
        if kit.stage.state != "stopping":
            kit.stop()


def test_two_people_split_one_harvest_and_each_label_is_stored_once(annotators):
    (a, b), where = annotators
    harvest = items(6)
    # every item reaches both (pub/sub), the first to claim it shows it: here a, b, a, b, ...
    for i, item in enumerate(harvest):
        first, second = (a, b) if i % 2 == 0 else (b, a)
        first.feed("items", item)
        second.feed("items", item)
    for kit in (a, b):
        kit.feed("manifests", make.manifest(item_ids=[i["item_id"] for i in harvest]))
    on_a, on_b = set(a.stage.desk.waiting_ids()), set(b.stage.desk.waiting_ids())
    assert on_a.isdisjoint(on_b) and on_a | on_b == {i["item_id"] for i in harvest}
    assert len(on_a) == len(on_b) == 3
    assert a.counters()["offered_elsewhere"] == b.counters()["offered_elsewhere"] == 3

    # resends (the uploader's, every 2 s) change nothing while the pages hold them
    for kit in (a, b):
        kit.feed("items", *harvest)
    assert set(a.stage.desk.waiting_ids()) == on_a and set(b.stage.desk.waiting_ids()) == on_b

    for item_id in on_a:
        a.stage.desk.label(item_id, 3)
    a.tick()
    assert not a.published("labelled"), "the cache is not whole: b's share waits for its person"
    for item_id in on_b:
        b.stage.desk.label(item_id, 3)
    b.tick()
    a.tick()
    for kit, ids in ((a, on_a), (b, on_b)):
        stored = [m["item_id"] for m in kit.published("acks") if m["status"] == "stored"]
        assert sorted(stored) == sorted(ids)  # each acknowledges the labels given on its page
        (labelled,) = kit.published("labelled")
        assert (labelled["items"], labelled["targets"], labelled["new_items"]) == (6, 6, 6)
        assert [m["status"] for m in kit.published("acks")][-1] == "manifest"
    dataset = Dataset(where)
    assert dataset.count(round_index=0) == 6
    assert set(dataset.labels(on_a | on_b).values()) == {3}
    dataset.close()


def test_what_waits_on_a_stopped_page_goes_to_the_other_at_once(annotators):
    (a, b), _ = annotators
    harvest = items(3)
    a.feed("items", *harvest)
    b.feed("items", *harvest)
    assert len(a.stage.desk.waiting_ids()) == 3 and not b.stage.desk.waiting_ids()
    a.stop()  # its claims are released
    b.feed("items", *harvest)  # the uploader's next resend
    assert len(b.stage.desk.waiting_ids()) == 3


def test_a_claim_lapses_when_its_annotator_stops_renewing_it(new_database):
    where = new_database()
    alice, bob = Claims(where, "alice"), Claims(where, "bob")
    assert alice.claim("x", lease_s=0.5)
    assert not bob.claim("x") and alice.holder("x") == "alice"
    assert alice.claim("x", lease_s=0.5)  # renewing one's own
    time.sleep(0.2)
    alice.renew(["x"], lease_s=0.5)
    time.sleep(0.4)
    assert not bob.claim("x"), "renewed: still alice's"
    time.sleep(0.3)  # alice killed: no renewal
    assert alice.holder("x") is None and bob.claim("x") and bob.holder("x") == "bob"
    alice.release(["x"])  # not hers any more: nothing happens
    assert bob.holder("x") == "bob"
    bob.release_all()
    assert bob.holder("x") is None
    alice.close()
    bob.close()
