<!-- lightslice-mi window room: 6 mm glass panes in the two window openings of room.xml (solid
     `dielectric` slabs, IOR 1.5). Authored for this project (CC0). Included by envmap_glazed.xml. -->
<scene version="3.0.0">
    <bsdf type="dielectric" id="glass">
        <float name="int_ior" value="1.5"/>
        <float name="ext_ior" value="1.0"/>
    </bsdf>
    <shape type="cube">
        <transform name="to_world"><scale x="0.003" y="0.7" z="0.7"/><translate x="3.1" y="1.6" z="-1.2"/></transform>
        <ref id="glass"/>
    </shape>
    <shape type="cube">
        <transform name="to_world"><scale x="0.003" y="0.7" z="0.7"/><translate x="3.1" y="1.6" z="1.2"/></transform>
        <ref id="glass"/>
    </shape>
</scene>
