#!/bin/bash
while [ ! -f odivla_s1_st/meta.json ] || ! grep -q '"step": 3000' odivla_s1_st/meta.json; do sleep 15; done
sleep 5
cd /work/main
/work/venv/bin/python -m divla_drake.eval sorting --policy '/work/exp26/odivla_s1_st?localizer=/work/exp25/loc_b' --setting seen --episodes 50 --seed 1000 --workers 2 --out /work/exp26/ev_odivla_st_loc > /work/exp26/ev_odivla_st_loc.log 2>&1
echo done-st-loc >> /work/exp26/queue.log
