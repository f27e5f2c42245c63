<connections>
    <crossing node="SZ" edges="s0 -s0" priority="true" width="4"/>
    <crossing node="NZ" edges="n0 -n0" priority="true" width="4"/>
    <crossing node="SJ" edges="sd_in sd_out" priority="true" width="4"/>
    <crossing node="NJ" edges="nd_in nd_out" priority="true" width="4"/>
</connections>
