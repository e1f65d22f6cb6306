"""The recorder's loss accounting (t2s_tools.bag.recording, ROS-free): sequence gaps per writer,
superseded latched values, several writers, the log's metadata record and the run summary's view."""
from __future__ import annotations

import json

from t2s_tools.bag.recording import (
    LossTracker,
    RecorderSettings,
    RecordSession,
    loss_report,
    read_losses,
)
from t2s_tools.bag.writer import qos_profile_dict

VOLATILE = [qos_profile_dict(depth=5000)]
LATCHED = [qos_profile_dict(depth=1, durability='transient_local')]


def test_gaps_head_and_a_restarted_writer_are_counted():
    t = LossTracker(volatile=True)
    for seq in (2, 3, 5, 6, 9):          # 1 before the first, 4, 7 and 8 missing
        t.add(seq)
    assert t.summary()['lost'] == 4 and t.summary()['writers'] == 1
    for seq in (1, 2, 4):                # a new writer (numbers start over): 3 missing
        t.add(seq)
    s = t.summary()
    assert s['lost'] == 5 and s['writers'] == 2 and s['received'] == 8
    t.note_writers(2)                    # two writers at once: interleaved numbers say nothing
    assert t.summary()['lost'] == -1


def test_latched_latest_values_are_superseded_not_lost():
    t = LossTracker(volatile=False, latest_only=True)
    for seq in (3, 7, 8):                # a late joiner gets the latest (3); 4..6 were replaced
        t.add(seq)
    s = t.summary()
    assert s['lost'] == 0 and s['superseded'] == 3
    u = LossTracker(volatile=True)
    u.add(0)                             # no sequence number from the middleware
    assert u.summary()['unsequenced'] == 1 and u.summary()['lost'] == 0


def test_the_log_carries_the_losses_and_the_summary_reports_them(tmp_path):
    out = tmp_path / 'run.mcap'
    session = RecordSession(RecorderSettings(output=str(out)))
    session.add_topic('/clock', 'rosgraph_msgs/msg/Clock', VOLATILE)
    session.add_topic('/t2s/sim/status', 'diagnostic_msgs/msg/DiagnosticArray', LATCHED)
    data = bytes(12)
    for seq in (1, 2, 3, 5):
        session.on_message('/clock', data, seq * 1000, seq * 1000, seq)
    for seq in (1, 4):
        session.on_message('/t2s/sim/status', bytes(8), seq, seq, seq)
    summary = json.loads(session.report(session.close(), as_json=True))
    assert summary['lost'] == 1 and summary['lost_per_topic'] == {'/clock': 1}
    losses = read_losses(str(out))
    assert losses['topics']['/clock']['lost'] == 1
    assert losses['topics']['/t2s/sim/status']['superseded'] == 2
    # /clock: 5 published (one missing in the middle), 7 expected -> 2 more missing at the end
    report = loss_report(str(out), {'/clock': 7})
    assert report['recorder_lost'] == 3 and report['recorder_lost_topics'] == {'/clock': 3}
    assert loss_report(str(out))['recorder_lost'] == 1
    assert report['recorder_superseded'] == {'/t2s/sim/status': 2}


def test_a_log_without_the_record_is_reported_not_taken_for_complete(tmp_path):
    from t2s_tools.bag.writer import BagWriter

    path = tmp_path / 'old.mcap'
    with BagWriter(str(path)) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock', offered_qos=VOLATILE)
    report = loss_report(str(path))
    assert report['recorder_lost'] == -1 and 'has no t2s_recorder record' in report['recorder_loss_error']
