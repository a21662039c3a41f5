#!/usr/bin/env python3
"""Reference rollouts of the upstream DART-VLN agent, for `dart-vln parity` (rollout fixtures).

Runs the upstream code itself (`GMapNavAgent.rollout` and `GMapObjectNavAgent.rollout` of
github.com/Japluto/DART-VLN, R2R and REVERIE), with
a tiny random-weight GridMM, synthetic feature files in the upstream HDF5 layout for a few real
scans, and `standin/MatterSim.py` in place of the simulator, once per DART variant, and records
per episode and step: the graph nodes, the fused logits, the probabilities before and after
anti-loop, the chosen action, the trajectory and (REVERIE) the predicted object.

This is a developer tool: it needs PyTorch, h5py, networkx and transformers (see README.md).
The product needs none of them. The upstream code is read from --upstream and never copied
into this repository; three literal 768s are made configurable in a scratch copy (see
`patch_upstream`).
"""

import argparse
import hashlib
import json
import math
import os
import random
import shutil
import sys
import tempfile
import types

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))

# DART variants as the upstream scripts spell them (`run_r2r.sh`: DYNAMIC_MEMORY_MODE, ANTI_LOOP_MODE).
VARIANTS = {
    'baseline': dict(mode='off', anti_loop=False),
    'update-only': dict(mode='update_only', anti_loop=False),
    'decay-only': dict(mode='decay_only', anti_loop=False),
    'full-mode': dict(mode='full', anti_loop=False),
    'decay+anti-loop': dict(mode='decay_only', anti_loop=True),
}


def patch_upstream(src, dst, grid_feat_size, max_action_steps):
    """Scratch copy of `map_nav_src` sized by the tiny config: the grid width instead of the
    literal 768s, and the step-embedding table instead of the literal 100."""
    shutil.copytree(src, dst)
    edits = {
        'models/vilmodel.py': [
            ('self.text_proj = nn.Linear(768, 768)',
             'self.text_proj = nn.Linear(config.hidden_size, config.grid_feat_size)'),
            ('self.grid_proj = nn.Linear(768, 768)',
             'self.grid_proj = nn.Linear(config.grid_feat_size, config.hidden_size)'),
            ('grid_map_input = torch.zeros(batch_size,14*14,768)',
             'grid_map_input = torch.zeros(batch_size,14*14,self.config.hidden_size)'),
            ('grid_map_embeds = torch.zeros(batch_size,max_cell_num,768)',
             'grid_map_embeds = torch.zeros(batch_size,max_cell_num,self.config.hidden_size)'),
        ],
        'models/vlnbert_init.py': [
            ('vis_config.max_action_steps = 100',
             'vis_config.max_action_steps = %d' % max_action_steps),
        ],
        'r2r/env.py': [
            ('semantic = semantic[:,1:].reshape((-1,768))',
             'semantic = semantic[:,1:].reshape((-1,%d))' % grid_feat_size),
        ],
        'reverie/env.py': [
            ('semantic = semantic[:,1:].reshape((-1,768))',
             'semantic = semantic[:,1:].reshape((-1,%d))' % grid_feat_size),
        ],
    }
    for rel, pairs in edits.items():
        path = os.path.join(dst, rel)
        text = open(path).read()
        for old, new in pairs:
            if text.count(old) != 1:
                raise SystemExit('%s: expected exactly one %r (another upstream commit?)' % (rel, old))
            text = text.replace(old, new)
        open(path, 'w').write(text)


def load_scan(conn_dir, scan):
    with open(os.path.join(conn_dir, '%s_connectivity.json' % scan)) as f:
        data = json.load(f)
    return [d['image_id'] for d in data if d['included']], {
        d['image_id']: (d['pose'][3], d['pose'][7], d['pose'][11]) for d in data}


def quantised(rng, shape, levels=8):
    """Random values on a coarse grid (k/levels, |k| <= levels): exact in f16, and compressible."""
    return (rng.integers(-levels, levels + 1, size=shape) / float(levels)).astype(np.float32)


OBJECT_FILE = 'obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5'


def write_objects(path, scans, conn_dir, cfg, seed):
    """Synthetic REVERIE object features: most viewpoints get 1-6 objects (features, attrs
    `directions` (heading, elevation), `sizes` (w, h) and integer `obj_ids`), the rest none."""
    import h5py
    rng = np.random.default_rng(seed + 1)
    next_id = 100
    with h5py.File(path, 'w') as f:
        for scan in scans:
            vps, _ = load_scan(conn_dir, scan)
            for vp in vps:
                if rng.random() < 0.25:
                    continue
                n = int(rng.integers(1, 7))
                ds = f.create_dataset('%s_%s' % (scan, vp),
                                      data=quantised(rng, (n, cfg['obj_feat_size'])).astype(np.float16),
                                      compression='gzip', compression_opts=9, shuffle=True)
                heading = rng.uniform(0, 2 * math.pi, size=n)
                elevation = rng.uniform(-0.5, 0.5, size=n)
                ds.attrs['directions'] = np.stack([heading, elevation], 1).astype(np.float32)
                sizes = np.stack([rng.integers(20, 640, size=n), rng.integers(20, 480, size=n)], 1)
                ds.attrs['sizes'] = sizes.astype(np.float32)
                ds.attrs['obj_ids'] = np.arange(next_id, next_id + n, dtype=np.int64)
                next_id += n


def write_features(out_dir, scans, conn_dir, cfg, seed):
    """Synthetic upstream feature files for every included viewpoint of `scans`."""
    import h5py
    rng = np.random.default_rng(seed)
    os.makedirs(out_dir, exist_ok=True)
    info = {}
    opts = dict(compression='gzip', compression_opts=9, shuffle=True, chunks=True)
    with h5py.File(os.path.join(out_dir, 'pth_vit_base_patch16_224_imagenet.hdf5'), 'w') as fv, \
            h5py.File(os.path.join(out_dir, 'clip_p32.hdf5'), 'w') as fg, \
            h5py.File(os.path.join(out_dir, 'depth.hdf5'), 'w') as fd:
        for scan in scans:
            vps, pos = load_scan(conn_dir, scan)
            for vp in vps:
                key = '%s_%s' % (scan, vp)
                fv.create_dataset(key, data=quantised(rng, (36, cfg['image_feat_size'])).astype(np.float16), **opts)
                fg.create_dataset(key, data=quantised(rng, (12, 50, cfg['grid_feat_size'])).astype(np.float16), **opts)
                # Depth only where GridMM samples it (rows/columns 9 + 18k), 0.5-4 m, so no two
                # patches share a position; a few samples are 0 (invalid patches). Elsewhere 0.
                depth = np.zeros((36, 128, 128), dtype=np.uint16)
                at = 9 + 18 * np.arange(7)
                depth[np.ix_(np.arange(36), at, at)] = rng.integers(2000, 16000, size=(36, 7, 7))
                for v in range(12, 24):
                    for _ in range(3):
                        r, c = rng.integers(0, 7, size=2)
                        depth[v, at[r], at[c]] = 0
                fd.create_dataset(key, data=depth, **opts)
                x, y, z = pos[vp]
                info[key] = {'x': x, 'y': y, 'z': z}
    return info


def pick_episodes(conn_dir, scans, per_scan, vocab, max_len, seed):
    """Synthetic episodes: start viewpoints and headings drawn from the real scans, token ids
    inside the tiny vocabulary. No annotation text is involved (nothing is scored)."""
    rng = random.Random(seed)
    out = []
    for scan in scans:
        vps, _ = load_scan(conn_dir, scan)
        for k, start in enumerate(rng.sample(sorted(vps), per_scan)):
            n = rng.randint(6, max_len)
            out.append({
                'instr_id': '%s_%d' % (scan, k),
                'path_id': k,
                'scan': scan,
                'path': [start],
                'heading': round(rng.uniform(0.0, 2 * math.pi), 4),
                'instruction': '',
                'instr_encoding': [1] + [rng.randrange(3, vocab) for _ in range(n - 2)] + [2],
            })
    return out


def make_args(parse_args, variant, cfg, max_action_len, task):
    sys.argv = ['main_nav.py']
    args = parse_args()
    args.test = True
    args.fusion = 'dynamic'
    args.enc_full_graph = True
    args.graph_sprels = True
    args.image_feat_size = cfg['image_feat_size']
    args.angle_feat_size = cfg['angle_feat_size']
    args.obj_feat_size = cfg['obj_feat_size']  # the checkpoint has og_head; R2R passes no objects
    args.num_l_layers = cfg['num_l_layers']
    args.num_pano_layers = cfg['num_pano_layers']
    args.num_x_layers = cfg['num_x_layers']
    args.max_action_len = max_action_len
    args.max_instr_len = cfg['max_position_embeddings']
    args.batch_size = 1
    args.world_size = 1
    args.feat_dropout = 0.0
    args.dropout = 0.0
    v = VARIANTS[variant]
    args.dynamic_memory_enabled = v['mode'] != 'off'
    args.dynamic_memory_mode = v['mode']
    args.dynamic_memory_decay_enabled = v['mode'] in ('decay_only', 'full')
    args.anti_loop_enabled = v['anti_loop']
    return args


def run_variant(up, task, variant, cfg, ckpt, episodes, feat_dir, conn_dir, max_action_len, revisit_penalty):
    """Upstream rollouts of one variant; returns {instr_id: record}."""
    import torch
    args = make_args(up.parse_args, variant, cfg, max_action_len, task)
    if VARIANTS[variant]['anti_loop'] and revisit_penalty is not None:
        args.anti_loop_revisit_penalty = revisit_penalty
    view_db = up.ImageFeaturesDB(os.path.join('..', 'datasets', 'R2R', 'features'), args.image_feat_size, is_train=False)
    data = [dict(e) for e in episodes]
    if task == 'r2r':
        env = up.NavBatch(view_db, data, conn_dir, batch_size=1,
                          angle_feat_size=args.angle_feat_size, seed=0, name='fixture',
                          dynamic_memory_cfg=args)
    else:
        for item in data:
            item['objId'] = None  # nothing is scored, so no target object
        obj_db = up.ObjectFeatureDB(os.path.join(feat_dir, OBJECT_FILE), args.obj_feat_size)
        env = up.NavBatch(view_db, obj_db, data, conn_dir, {}, batch_size=1,
                          angle_feat_size=args.angle_feat_size, max_objects=args.max_objects,
                          seed=0, name='fixture', dynamic_memory_cfg=args)
    agent = up.Agent(args, env, rank=0)
    state = torch.load(ckpt, map_location='cpu', weights_only=False)['vln_bert']['state_dict']
    state = {k[len('module.'):] if k.startswith('module.') else k: v for k, v in state.items()}
    missing, unexpected = agent.vln_bert.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise SystemExit('checkpoint does not fit the model: missing %s, unexpected %s' % (missing, unexpected))
    agent.vln_bert.eval()

    records = {}
    cur = {}
    done = set()

    orig_gmap = agent._nav_gmap_variable

    def nav_gmap_variable(obs, gmaps):
        out = orig_gmap(obs, gmaps)
        ob = obs[0]
        if ob['instr_id'] in done:
            # `BaseAgent.test` runs one more batch to notice it has looped: not recorded.
            cur['step'] = {}
            return out
        rec = records.setdefault(ob['instr_id'], {'steps': []})
        cur['step'] = {'viewpoint': ob['viewpoint'], 'nodes': out['gmap_vpids'][0][1:],
                       'view_index': int(ob['viewIndex']),
                       'candidates': [c['viewpointId'] for c in ob['candidate']]}
        rec['steps'].append(cur['step'])
        return out
    agent._nav_gmap_variable = nav_gmap_variable

    orig_model = agent.vln_bert.forward

    def model_forward(mode, batch):
        out = orig_model(mode, batch)
        if mode == 'navigation':
            logits = out['fused_logits'][0].detach().double().numpy()
            cur['step']['fused_logits'] = [float(x) if np.isfinite(x) else None for x in logits]
            probs = torch.softmax(out['fused_logits'], 1)[0].detach().double().numpy()
            cur['step']['probs'] = [float(x) for x in probs]
        return out
    agent.vln_bert.forward = model_forward

    orig_rollout = agent.rollout

    def rollout(*a, **k):
        trajs = orig_rollout(*a, **k)
        done.update(t['instr_id'] for t in trajs)
        return trajs
    agent.rollout = rollout

    orig_anti = agent._apply_anti_loop_penalty

    def anti_loop(nav_probs, *a, **k):
        adjusted = orig_anti(nav_probs, *a, **k)
        pen = (nav_probs - adjusted)[0].detach().double().numpy()
        cur['step']['penalties'] = [float(x) for x in pen]
        cur['step']['action'] = int(torch.argmax(adjusted[0]).item())
        return adjusted
    agent._apply_anti_loop_penalty = anti_loop

    agent.test(use_dropout=False, feedback='argmax')
    for instr_id, traj in agent.results.items():
        records[instr_id]['trajectory'] = [vp for seg in traj['path'] for vp in seg]
        if task == 'reverie':
            pred = traj.get('pred_objid')
            records[instr_id]['pred_objid'] = None if pred is None else str(pred)
    # The counters include the extra batch; recount over the recorded steps.
    stats = {'anti_loop_trigger_count': 0, 'anti_loop_action_changed_count': 0}
    for rec in records.values():
        for st in rec['steps']:
            if any(p > 0 for p in st['penalties']):
                stats['anti_loop_trigger_count'] += 1
                if st['action'] != int(np.argmax(st['probs'])):
                    stats['anti_loop_action_changed_count'] += 1
    return records, stats


def upstream_modules(task):
    """The upstream parser, batch env and agent of `task` (imported from the scratch copy)."""
    up = types.SimpleNamespace()
    from utils.data import ImageFeaturesDB
    up.ImageFeaturesDB = ImageFeaturesDB
    if task == 'r2r':
        from r2r.parser import parse_args
        from r2r.env import R2RNavBatch
        from r2r.agent import GMapNavAgent
        up.parse_args, up.NavBatch, up.Agent = parse_args, R2RNavBatch, GMapNavAgent
    else:
        from reverie.parser import parse_args
        from reverie.env import ReverieObjectNavBatch
        from reverie.agent_obj import GMapObjectNavAgent
        from reverie.data_utils import ObjectFeatureDB
        up.parse_args, up.NavBatch, up.Agent = parse_args, ReverieObjectNavBatch, GMapObjectNavAgent
        up.ObjectFeatureDB = ObjectFeatureDB
    return up


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--tasks', default='r2r,reverie', help='comma-separated: r2r, reverie')
    p.add_argument('--upstream', required=True, help='map_nav_src of a DART-VLN checkout (e.g. commit 109952b)')
    p.add_argument('--upstream-commit', default='109952b', help='recorded in meta.json')
    p.add_argument('--data', default=os.path.join(HERE, '..', '..', '..', 'shared', 'data'))
    p.add_argument('--checkpoint', required=True, help='tiny GridMM checkpoint in the upstream .pt format')
    p.add_argument('--config', required=True, help='meta.json whose "config" sizes the checkpoint')
    p.add_argument('--out', required=True)
    p.add_argument('--scans', default='8194nk5LbLH,pLe4wQe7qrG')
    p.add_argument('--episodes-per-scan', type=int, default=6)
    p.add_argument('--max-action-len', type=int, default=8)
    p.add_argument('--seed', type=int, default=0)
    a = p.parse_args()

    import torch
    import transformers
    transformers.logging.set_verbosity_error()
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    # CPU-only torch: the upstream code calls .cuda() everywhere.
    torch.Tensor.cuda = lambda self, *x, **k: self
    torch.nn.Module.cuda = lambda self, *x, **k: self

    with open(a.config) as f:
        cfg = json.load(f)['config']
    scans = a.scans.split(',')
    conn_dir = os.path.join(a.data, 'connectivity')
    out = os.path.abspath(a.out)
    feat_dir = os.path.join(out, 'features')
    positions = write_features(feat_dir, scans, conn_dir, cfg, a.seed)
    write_objects(os.path.join(feat_dir, OBJECT_FILE), scans, conn_dir, cfg, a.seed)
    episodes = pick_episodes(conn_dir, scans, a.episodes_per_scan, cfg['vocab_size'],
                             cfg['max_position_embeddings'], a.seed)

    scratch = tempfile.mkdtemp(prefix='dart-upstream-')
    src = os.path.join(scratch, 'map_nav_src')
    patch_upstream(a.upstream, src, cfg['grid_feat_size'], cfg['max_action_steps'])
    # The tiny BERT-style config the model is built from (`PretrainedConfig.from_pretrained`).
    bert_dir = os.path.join(scratch, 'bert-base')
    os.makedirs(bert_dir)
    bert_cfg = dict(cfg, model_type='bert', hidden_act='gelu', hidden_dropout_prob=0.0,
                    attention_probs_dropout_prob=0.0, initializer_range=0.02, pad_token_id=0)
    with open(os.path.join(bert_dir, 'config.json'), 'w') as f:
        json.dump(bert_cfg, f)
    os.environ['BERT_BASE_DIR'] = bert_dir
    # EnvBatch reads its grid features and viewpoint_info.json from "../datasets/R2R/features"
    # (relative to the cwd). The positions file is the connectivity poses, so it stays in the
    # scratch folder: our side reads the same positions from the connectivity files.
    env_feats = os.path.join(scratch, 'datasets', 'R2R', 'features')
    os.makedirs(env_feats)
    for name in os.listdir(feat_dir):
        os.symlink(os.path.join(feat_dir, name), os.path.join(env_feats, name))
    with open(os.path.join(env_feats, 'viewpoint_info.json'), 'w') as f:
        json.dump(positions, f, sort_keys=True)
    os.chdir(src)
    sys.path.insert(0, os.path.join(HERE, 'standin'))
    sys.path.insert(0, src)
    for name in ('tensorboardX',):
        if name not in sys.modules:
            try:
                __import__(name)
            except ImportError:
                sys.modules[name] = types.ModuleType(name)

    with open(a.checkpoint, 'rb') as f:
        ckpt_sha = hashlib.sha256(f.read()).hexdigest()
    for task in a.tasks.split(','):
        up = upstream_modules(task)
        runs = {}
        plan = [(v, None) for v in VARIANTS] + [('decay+anti-loop', 0.06)]
        for variant, rev in plan:
            name = variant if rev is None else '%s@revisit=%g' % (variant, rev)
            recs, stats = run_variant(up, task, variant, cfg, a.checkpoint, episodes, feat_dir,
                                      conn_dir, a.max_action_len, rev)
            runs[name] = {'variant': variant,
                          'revisit_penalty': rev if rev is not None else 0.0,
                          'anti_loop_stats': stats,
                          'episodes': recs}
            print('%-8s %-28s %d episodes, %d steps' % (
                task, name, len(recs), sum(len(r['steps']) for r in recs.values())))
        meta = {
            'what': 'upstream DART-VLN rollouts (%s, batch 1, argmax) with a tiny random GridMM' % task.upper(),
            'task': task,
            'features': '../features',
            'upstream': {'repo': 'github.com/Japluto/DART-VLN', 'commit': a.upstream_commit},
            'torch': torch.__version__,
            'checkpoint_sha256': ckpt_sha,
            'config': cfg,
            'max_action_len': a.max_action_len,
            'scans': scans,
            'episodes': episodes,
            'anti_loop': {'backtrack_penalty': 0.22, 'revisit_thresh': 2, 'min_step': 1},
        }
        task_dir = os.path.join(out, task)
        os.makedirs(task_dir, exist_ok=True)
        with open(os.path.join(task_dir, 'meta.json'), 'w') as f:
            json.dump(meta, f, indent=1)
        with open(os.path.join(task_dir, 'rollouts.json'), 'w') as f:
            json.dump(runs, f, indent=None, separators=(',', ':'))
    shutil.rmtree(scratch)


if __name__ == '__main__':
    main()
