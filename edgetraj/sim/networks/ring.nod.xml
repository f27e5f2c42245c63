<nodes>
    <node id="S0" x="0" y="0" type="priority"/>
    <node id="SZ" x="70" y="0" type="priority"/>
    <node id="SJ" x="150" y="0" type="priority"/>
    <node id="S1" x="240" y="0" type="priority"/>
    <node id="E0" x="270" y="30" type="priority"/>
    <node id="E1" x="270" y="90" type="priority"/>
    <node id="N0" x="240" y="120" type="priority"/>
    <node id="NZ" x="170" y="120" type="priority"/>
    <node id="NJ" x="80" y="120" type="priority"/>
    <node id="N1" x="0" y="120" type="priority"/>
    <node id="W0" x="-30" y="90" type="priority"/>
    <node id="W1" x="-30" y="30" type="priority"/>
    <node id="SD" x="150" y="-50" type="dead_end"/>
    <node id="ND" x="80" y="170" type="dead_end"/>
</nodes>
