"""The claim's numbers are rendered, never typed: the README, experiments/claim/README.md and summary.md
agree with the committed result files; the files record what made them; the CLI refuses bad input."""
import dataclasses, json, subprocess, sys
from pathlib import Path
import pytest

from bsdual.claim import ARMS, CAMERA_KEYS, LATER_KEYS, PROXY_KEYS, REGIMES, load_results, readme_summary, report_markdown
from bsdual.config import Config

ROOT = Path(__file__).resolve().parents[1]
CLAIM = ROOT / 'experiments' / 'claim'


@pytest.fixture(scope='module')
def results():
    res = load_results(CLAIM)
    assert set(res) >= set(REGIMES), f'experiments/claim/ lacks {set(REGIMES) - set(res)}'
    return res


def test_summary_and_report_are_rendered_from_the_result_files(results):
    assert (CLAIM / 'summary.md').read_text() == readme_summary(results) + '\n'
    assert (CLAIM / 'README.md').read_text() == report_markdown(results) + '\n'


def test_the_readme_states_the_claim_as_its_files_give_it(results):
    readme = (ROOT / 'README.md').read_text()
    for line in readme_summary(results).splitlines():
        assert line in readme, f'README.md does not say, as experiments/claim/ gives it:\n{line}'
    sys.path.insert(0, str(ROOT / 'tools'))
    import make_readme
    assert make_readme.render() == readme                      # nothing typed around it either


def test_result_files_record_commit_precision_every_key_and_the_command(results):
    fields = {f.name for f in dataclasses.fields(Config)}
    for r in (results[k] for k in REGIMES):
        assert r['precision'] == 'fp32'
        assert r['commits'] and all(len(c) >= 40 and c != 'unknown' for c in r['commits'])
        assert r['commands'] and all('bsdual.claim' in c or 'claim' in c for c in r['commands'])
        for arm, cfg in r['config'].items():                  # keys added later: at their old value
            assert set(cfg) >= fields - {'name'} - set(LATER_KEYS), arm
    for k, v in LATER_KEYS.items():
        assert getattr(Config(), k) == v
        for arm in r['family']:
            assert all(cfg_key in r['config'][arm] for cfg_key, _ in ARMS[arm].items())
            assert all(r['config'][arm][k] == v for k, v in ARMS[arm].items())


def test_claim_cli_refuses_bad_input(tmp_path):
    main = 'import sys; from bsdual.claim import claim_main; sys.exit(claim_main(sys.argv[1:]))'
    r = subprocess.run([sys.executable, '-c', main, 'run', '--regime', 'in_domain', '--seeds', '0',
                        '--arms', 'dual,bogus', '--out', str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown arm(s) ['bogus']" in r.stderr
    r = subprocess.run([sys.executable, '-c', main, 'collect', '--runs', str(tmp_path / 'none'),
                        '--out', str(tmp_path / 'o')], capture_output=True, text=True)
    assert r.returncode == 2 and 'no finished seed' in r.stderr
    assert not (tmp_path / 'o' / 'README.md').exists()


def test_round2_points_record_commit_every_key_and_the_command(results):
    fields = {f.name for f in dataclasses.fields(Config)}
    fams = results.get('round2', {}).get('families', {})
    ran = [p for f in fams.values() for p in f['points'].values() if p['run'] and p.get('round') != 1]
    for p in ran:
        assert p['commits'] and all(len(c) >= 40 and not c.endswith('+dirty') for c in p['commits'])
        assert p['commands'] and all(c.startswith('python -m bsdual.claim run') for c in p['commands'])
        later = {**PROXY_KEYS, **CAMERA_KEYS}
        for arm, cfg in p['config'].items():                  # proxy, camera keys: added later
            assert set(cfg) >= fields - {'name'} - set(later), arm
            assert all(cfg.get(k, v) == v for k, v in later.items()), arm
            assert cfg['precision'] == 'fp32', arm

