#!/usr/bin/env python3
"""Latency of the upstream GridMM model in PyTorch, with the shapes of `dart-vln bench model`.

Builds the upstream `GlocalTextPathNavCMT` (github.com/Japluto/DART-VLN, full size: bert-base
sizes, 9 text / 2 panorama / 4 fusion layers) with random weights and times, per call, the
median and minimum of --runs runs after one warm-up, in eval mode under `torch.no_grad()`:
language (80 tokens), panorama (40 view tokens) and navigation at step t (1 + 4t graph nodes,
41 local tokens, 588·t grid patches in random cells, decay off). This is a developer tool for
comparing the two implementations on one machine; it needs PyTorch and transformers 4.x and the
upstream code (read from --upstream, never copied here).

    python bench_torch.py --upstream /tmp/DART-VLN/map_nav_src --threads 2 --steps 1,7 --runs 7
"""

import argparse
import statistics
import sys
import time


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--upstream', required=True, help='map_nav_src of a DART-VLN checkout')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--steps', default='1,7')
    p.add_argument('--runs', type=int, default=7)
    a = p.parse_args()

    import torch
    import transformers
    transformers.logging.set_verbosity_error()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    sys.path.insert(0, a.upstream)
    from models.vilmodel import GlocalTextPathNavCMT

    cfg = transformers.BertConfig()  # bert-base-uncased sizes (768 / 12 / 3072, 30522 tokens)
    for k, v in dict(max_action_steps=100, image_feat_size=768, angle_feat_size=4, obj_feat_size=0,
                     obj_loc_size=3, num_l_layers=9, num_pano_layers=2, num_x_layers=4,
                     graph_sprels=True, glocal_fuse=True, dynamic_memory_enabled=False,
                     dynamic_memory_mode='off', fix_lang_embedding=False, fix_pano_embedding=False,
                     fix_local_branch=False, update_lang_bert=True, output_attentions=False,
                     pred_head_dropout_prob=0.1, use_lang2visn_attn=False).items():
        setattr(cfg, k, v)
    model = GlocalTextPathNavCMT(cfg).eval()
    params = sum(x.numel() for x in model.parameters())

    def timed(f):
        f()
        ms = []
        for _ in range(a.runs):
            t = time.perf_counter()
            f()
            ms.append((time.perf_counter() - t) * 1e3)
        return statistics.median(ms), min(ms)

    rows = []
    with torch.no_grad():
        L, NP, H = 80, 40, 768
        txt_ids = torch.randint(0, cfg.vocab_size, (1, L))
        txt_masks = torch.ones(1, L, dtype=torch.bool)
        rows.append(('language (80 tokens)',) + timed(lambda: model('language', {'txt_ids': txt_ids, 'txt_masks': txt_masks})))
        txt = model('language', {'txt_ids': txt_ids, 'txt_masks': txt_masks})
        nav_types = torch.zeros(1, NP, dtype=torch.long)
        nav_types[0, :4] = 1
        pano_in = {'view_img_fts': torch.randn(1, NP, 768), 'obj_img_fts': None,
                   'loc_fts': torch.randn(1, NP, 7), 'nav_types': nav_types,
                   'view_lens': torch.tensor([NP]), 'obj_lens': None}
        rows.append(('panorama (40 tokens)',) + timed(lambda: model('panorama', pano_in)))
        pano, _ = model('panorama', pano_in)
        for t in [int(x) for x in a.steps.split(',')]:
            ng, nv, npatch = 1 + 4 * t, NP + 1, 588 * t
            visited = torch.zeros(1, ng, dtype=torch.bool)
            visited[0, 1:t + 1] = True
            nav_mask = torch.zeros(1, nv, dtype=torch.bool)
            nav_mask[0, :5] = True
            grid_map = torch.randint(0, 196, (npatch,)).float()
            grid_map[torch.rand(npatch) < 0.025] = -1
            batch = {
                'txt_embeds': txt, 'txt_masks': txt_masks,
                'gmap_img_embeds': torch.randn(1, ng, H), 'gmap_step_ids': torch.clamp(torch.arange(ng), max=t)[None],
                'gmap_pos_fts': torch.randn(1, ng, 7), 'gmap_masks': torch.ones(1, ng, dtype=torch.bool),
                'gmap_pair_dists': torch.zeros(1, ng, ng), 'gmap_visited_masks': visited,
                'gmap_vpids': [[None] + ['n%d' % j for j in range(1, ng)]],
                'vp_img_embeds': torch.cat([torch.zeros(1, 1, H), pano], 1), 'vp_pos_fts': torch.randn(1, nv, 14),
                'vp_masks': torch.ones(1, nv, dtype=torch.bool), 'vp_nav_masks': nav_mask, 'vp_obj_masks': None,
                'vp_cand_vpids': [[None] + ['n%d' % (ng - j) for j in range(1, 5)] + [None] * (nv - 5)],
                'grid_fts': [torch.randn(npatch, 768).half()], 'grid_map': [grid_map],
                'gridmap_pos_fts': torch.randn(1, 196, 5),
                'grid_age': [torch.zeros(npatch)], 'grid_visit_count': [torch.ones(npatch)],
                'grid_novelty_ema': [torch.ones(npatch)],
            }
            rows.append(('navigation t=%d' % t,) + timed(lambda: model('navigation', batch)))

    print('upstream GridMM in PyTorch %s (%.1f M parameters, %d threads, f32 CPU)' % (
        torch.__version__, params / 1e6, a.threads))
    print('%-24s %11s %9s' % ('call', 'median ms', 'min ms'))
    for name, med, mn in rows:
        print('%-24s %11.1f %9.1f' % (name, med, mn))


if __name__ == '__main__':
    main()
