# Lab Tour (thesis Figs. 21-23): session 1 = 2 laps of the small loop, session 2 = 2 laps of the large loop
name: lab_tour
tour: lab
laps: 2.0          # laps of each session
fps: 5.0
preset: virtual_tour
start: 0.4         # where session 2 starts on the large loop (fraction of a lap from its top-left corner)
